"""Ground-truth consistency: frame i's depth, moved by the ground-truth poses into frame j, matches frame j."""

from __future__ import annotations

from functools import cache

import numpy as np
import torch

from geometry.camera import camera_rays, depth_to_points, points_to_pixels
from synth import PathOptions, build_scene, camera_path, default_intrinsics
from synth import render as _render
from synth.raycast import cast, cast_frames
from synth.render import torch_threads

K = default_intrinsics(96, 64)


def render(*args, **kwargs):
    with torch_threads(1):
        return _render(*args, **kwargs)


@cache
def _sequence(family="workshop", seed=3, n=40):
    scene = build_scene(seed=seed, family=family)
    poses = camera_path(scene, seed=seed, options=PathOptions(n_frames=n))
    return scene, poses, render(scene, T_world_cam=poses, intrinsics=K)


def test_shapes_and_values():
    scene, poses, out = _sequence()
    assert out.rgb.shape == (40, 64, 96, 3) and out.rgb.dtype == np.uint8
    assert out.depth.shape == (40, 64, 96) and out.depth.dtype == np.float32
    assert out.depth.min() > 0.2 and out.depth.max() < np.linalg.norm(scene.room)
    assert out.rgb.std() > 10  # textured, not flat
    single = render(scene, T_world_cam=poses[5], intrinsics=K)
    np.testing.assert_array_equal(single.rgb, out.rgb[5])
    # depth up to float32 round-off: a batch of one and a batch of 40 take different vector paths on some CPUs
    # (equal bit for bit on an AVX-512 Intel machine, 1-ulp differences on an AVX2 AMD one)
    np.testing.assert_allclose(single.depth, out.depth[5], rtol=1e-6, atol=0)


def test_fast_image_path_equals_general_ray_cast():
    scene, poses, _ = _sequence()
    T = scene.tensors()
    Tb = torch.as_tensor(poses[[0, 17, 33]], dtype=torch.float32)
    rays = camera_rays(K)
    with torch_threads(1):
        fast = cast_frames(Tb, rays, T, fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy)
        dirs = torch.einsum("bij,hwj->bhwi", Tb[:, :3, :3], rays).reshape(-1, 3)
        origins = Tb[:, None, None, :3, 3].expand(3, K.height, K.width, 3).reshape(-1, 3)
        ref = cast(origins, dirs, T)
    torch.testing.assert_close(fast.t.reshape(-1), ref.t, atol=1e-5, rtol=1e-5)
    assert float((fast.face.reshape(-1) == ref.face).float().mean()) > 0.999


def _reproject(depth_i, T_i, T_j):
    pts = depth_to_points(torch.as_tensor(depth_i, dtype=torch.float64), K).reshape(-1, 3)
    T_ji = np.linalg.inv(T_j) @ T_i
    pj = pts @ torch.as_tensor(T_ji[:3, :3]).T + torch.as_tensor(T_ji[:3, 3])
    return points_to_pixels(pj, K)


def test_depth_moved_by_gt_poses_matches_other_frame():
    scene, poses, out = _sequence()
    T = scene.tensors()
    for i, j in [(0, 6), (10, 18), (25, 39)]:
        uv, z, valid = _reproject(out.depth[i], poses[i], poses[j])
        assert valid.float().mean() > 0.3  # the frames overlap
        # exact check: cast frame j's ray through the reprojected (sub-pixel) position
        Tj = torch.as_tensor(poses[j])
        uvv = uv[valid]
        d_cam = torch.stack([(uvv[:, 0] - K.cx) / K.fx, (uvv[:, 1] - K.cy) / K.fy, torch.ones(len(uvv),
                            dtype=uvv.dtype)], 1)
        hits = cast(Tj[:3, 3].expand(len(uvv), 3).float(), (d_cam @ Tj[:3, :3].T).float(), T)
        zj = z[valid].float()
        rel = (hits.t - zj).abs() / zj
        visible = rel < 1e-3
        assert visible.float().mean() > 0.85, (i, j, float(visible.float().mean()))
        # every disagreement is an occlusion in frame j (something nearer), never a surface behind
        assert bool((hits.t[~visible] < zj[~visible]).all())
        # nearest-pixel comparison with frame j's rendered depth: small errors where both see the same surface
        px = torch.round(uvv).long()
        dj = torch.as_tensor(out.depth[j])[px[:, 1], px[:, 0]]
        same = visible & (torch.as_tensor(out.face[j].astype(np.int64))[px[:, 1], px[:, 0]]
                          == hits.face)
        err = ((dj - zj).abs() / zj)[same]
        assert float(err.median()) < 0.01 and float((err < 0.05).float().mean()) > 0.97


def test_colour_is_view_independent():
    scene, poses, out = _sequence()
    i, j = 10, 16
    uv, z, valid = _reproject(out.depth[i], poses[i], poses[j])
    px = torch.round(uv).long()
    near = valid & ((uv - px).abs().max(-1).values < 0.15)  # nearly pixel-aligned reprojections
    idx = near.nonzero()[:, 0]
    ci = torch.as_tensor(out.rgb[i].reshape(-1, 3).astype(np.float32))[idx]
    cj = torch.as_tensor(out.rgb[j].astype(np.float32))[px[idx, 1], px[idx, 0]]
    dj = torch.as_tensor(out.depth[j])[px[idx, 1], px[idx, 0]]
    same = (dj - z[idx].float()).abs() / z[idx].float() < 0.01
    diff = (ci - cj).abs().mean(-1)[same]
    assert len(diff) > 100 and float(diff.median()) < 12.0


def test_noise_is_deterministic():
    scene, poses, out = _sequence()
    a = render(scene, T_world_cam=poses[:2], intrinsics=K, noise=0.02, noise_seed=1)
    b = render(scene, T_world_cam=poses[:2], intrinsics=K, noise=0.02, noise_seed=1)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.rgb, out.rgb[:2])
