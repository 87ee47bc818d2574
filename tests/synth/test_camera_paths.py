"""Camera paths: rigid OpenCV poses, smooth hand-held motion, loops that close, never inside objects."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth import PathOptions, build_scene, camera_path, look_at


@cache
def _scene(family="apartment", seed=4):
    return build_scene(seed=seed, family=family)


def _step_stats(P):
    dt = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1))
    return dt, ang


def test_look_at_is_opencv_and_rigid():
    T = look_at(np.array([0.0, 0, 1]), np.array([1.0, 0, 1]))
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y down (world z up)
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-12)  # x right
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


@pytest.mark.parametrize("family", ["apartment", "office", "neon"])
def test_smooth_and_collision_free(family):
    s = _scene(family)
    P = camera_path(s, seed=4, options=PathOptions(n_frames=300))
    R = P[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    assert not s.inside_object(P[:, :3, 3], margin=0.25).any()
    dt, ang = _step_stats(P)
    assert dt.max() < 0.06 and ang.max() < 4.0  # at 30 fps: < 1.8 m/s and < 120 deg/s
    assert dt.mean() > 0.003  # it moves
    # smooth: accelerations are small compared with the velocity
    acc = np.linalg.norm(np.diff(P[:, :3, 3], n=2, axis=0), axis=1)
    assert np.median(acc) < 0.5 * np.median(dt)


def test_loop_closes_and_open_path_does_not():
    s = _scene()
    loop = camera_path(s, seed=1, options=PathOptions(n_frames=200, loop=True))
    dt, ang = _step_stats(loop)
    closing = np.linalg.norm(loop[-1, :3, 3] - loop[0, :3, 3])
    assert closing < 3 * dt.mean()  # the last frame is one step before the first
    rel = Rotation.from_matrix(loop[-1, :3, :3].T @ loop[0, :3, :3]).magnitude()
    assert np.degrees(rel) < 3 * ang.mean() + 0.5
    path = camera_path(s, seed=1, options=PathOptions(n_frames=200, loop=False))
    assert np.linalg.norm(path[-1, :3, 3] - path[0, :3, 3]) > 0.5


def test_deterministic_and_seed_dependent():
    s = _scene()
    a = camera_path(s, seed=2, options=PathOptions(n_frames=50))
    np.testing.assert_array_equal(a, camera_path(s, seed=2, options=PathOptions(n_frames=50)))
    assert not np.allclose(a, camera_path(s, seed=3, options=PathOptions(n_frames=50)))
    with pytest.raises(ValueError):
        camera_path(s, seed=2, options=PathOptions(n_frames=0))
    with pytest.raises(ValueError, match="look"):
        camera_path(s, seed=2, options=PathOptions(n_frames=5, look="up"))


def test_short_sequences_keep_walking_speed():
    for family in ("office", "lowtex"):
        for seed in range(4):
            s = build_scene(seed=seed, family=family)
            for n in (30, 1000):
                P = camera_path(s, seed=seed, options=PathOptions(n_frames=n))
                dt, _ = _step_stats(P)
                assert dt.max() < 0.05, (family, seed, n)  # < 1.5 m/s at 30 fps
                assert not s.inside_object(P[:, :3, 3], margin=0.15).any()
