"""Exports of run folders written from a known camera (tests/export/synthetic_run.py): axis conventions, the
estimated focal, source-resolution images, downsampling and the refusals."""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest

from export.cli import main
from export.errors import ExportError
from export.focal import estimate_focal
from export.points import MapPoints, voxel_downsample
from tests.export.synthetic_run import make_run, world_points


def _transforms(out):
    return json.loads((out / "transforms.json").read_text())


def test_nerfstudio_axes_on_a_camera_of_known_orientation(tmp_path):
    """A world point seen at pixel (u, v) lies on nerfstudio's ray of that pixel: origin the camera centre,
    direction ``R_gl @ ((u + 0.5 - cx) / fx, -(v + 0.5 - cy) / fy, -1)`` (OpenGL axes, corner pixel coordinates)."""
    syn = make_run(tmp_path, n_frames=4, kf_every=3)
    out = tmp_path / "ns"
    assert main([str(syn.path), "--format", "nerfstudio", "--out", str(out)]) == 0
    t = _transforms(out)
    # the first camera is the world frame: OpenCV -> OpenGL flips y and z
    np.testing.assert_allclose(np.asarray(t["frames"][0]["transform_matrix"]), np.diag([1.0, -1, -1, 1]), atol=1e-12)
    fx, fy, cx, cy = syn.K
    for fr in t["frames"]:
        i = fr["frame_index"]
        M = np.asarray(fr["transform_matrix"])
        # the camera turned by +0.04 i rad about its y axis: with y flipped to up, that is -0.04 i about up
        a = 0.04 * i
        np.testing.assert_allclose(M[:3, :3], [[np.cos(a), 0, -np.sin(a)], [0, -1, 0], [-np.sin(a), 0, -np.cos(a)]],
                                   atol=1e-9)
        for u, v, z in [(10, 20, 2.0), (100, 70, 3.5), (64, 5, 1.2)]:
            X = world_points(syn.T_world_cam[i], np.array([[(u - cx) / fx * z, (v - cy) / fy * z, z]]))[0]
            d_gl = np.array([(u + 0.5 - t["cx"]) / t["fl_x"], -(v + 0.5 - t["cy"]) / t["fl_y"], -1.0])
            d = M[:3, :3] @ d_gl
            ray = X - M[:3, 3]
            np.testing.assert_allclose(np.cross(ray, d), 0, atol=1e-9)
            assert ray @ d > 0  # in front of the camera, not behind it


def test_estimated_focal_within_5_percent_of_the_truth(tmp_path):
    """A run without intrinsics: the focal comes from the pointmaps (2 % noise on x/z, y/z, 3 % outliers)."""
    syn = make_run(tmp_path, n_frames=7, kf_every=3, f=120.0, calibrated=False, noise=0.02, seed=3)
    rng = np.random.default_rng(0)
    for f in (syn.path / "keyframes").glob("*.npz"):
        d = dict(np.load(f))
        pm = d["pointmap"]
        bad = rng.random(pm.shape[:2]) < 0.03
        pm[bad, :2] = rng.uniform(-2, 2, (bad.sum(), 2))
        np.savez(f, **d)
    out = tmp_path / "ns"
    assert main([str(syn.path), "--format", "nerfstudio", "--out", str(out)]) == 0
    t = _transforms(out)
    assert abs(t["fl_x"] / 120.0 - 1) < 0.05 and t["fl_x"] == t["fl_y"]
    assert (t["cx"], t["cy"]) == (t["w"] / 2, t["h"] / 2)
    assert json.loads((out / "export.json").read_text())["intrinsics"] == "estimated"


def test_focal_estimate_is_robust_to_outliers():
    """Least squares alone is pulled far off by 10 % wild points; the Weiszfeld iteration is not."""
    H, W, f = 48, 64, 70.0
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 1.5 + 0.2 * np.cos(u / 7)
    pm = np.stack([(u - (W - 1) / 2) / f * z, (v - (H - 1) / 2) / f * z, z], -1)
    bad = np.random.default_rng(1).random((H, W)) < 0.1
    pm[bad, :2] *= 0.2
    conf = np.ones((H, W))
    est = estimate_focal(pm, conf, cx=(W - 1) / 2, cy=(H - 1) / 2, stride=1)
    ls = estimate_focal(pm, conf, cx=(W - 1) / 2, cy=(H - 1) / 2, stride=1, iterations=0)
    assert abs(est / f - 1) < 0.01 < abs(ls / f - 1)
    with pytest.raises(ExportError, match="no keyframe pixel"):
        estimate_focal(pm, np.zeros((H, W)), cx=0, cy=0, min_conf=1.0)


def test_source_images_and_every_frame(tmp_path, pycolmap):
    """``--frames all --images source``: the input read again at its own size (136x100, the working image is its
    centre crop at (4, 2)); intrinsics shifted by the crop; a lost frame is left out; tracks name source pixels."""
    syn = make_run(tmp_path, n_frames=6, kf_every=3, lost=(4,))
    out = tmp_path / "colmap"
    assert main([str(syn.path), "--format", "colmap", "--out", str(out), "--frames", "all", "--images",
                 "source"]) == 0
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    names = sorted(im.name for im in rec.images.values())
    assert names == [f"frame_{i:06d}.png" for i in (0, 1, 2, 3, 5)]
    left, top, _, _ = syn.crop
    assert (left, top) == (4, 2)
    fx, fy, cx, cy = syn.K
    cam = rec.camera(1)
    assert (cam.width, cam.height) == (136, 100)
    np.testing.assert_allclose(cam.params, [fx, fy, cx + 0.5 + left, cy + 0.5 + top])
    for im in rec.images.values():
        i = int(im.name[6:12])
        np.testing.assert_array_equal(cv2.imread(str(out / "images" / im.name))[..., ::-1], syn.source_frames[i])
        np.testing.assert_allclose(im.projection_center(), syn.T_world_cam[i][:3], atol=1e-9)
    n = 0
    for p in list(rec.points3D.values())[::11]:
        for el in p.track.elements:
            im = rec.image(el.image_id)
            xy = np.asarray(im.points2D[el.point2D_idx].xy)
            proj = cam.img_from_cam(np.asarray(im.cam_from_world() * p.xyz)[None])[0]
            assert np.abs(proj - xy).max() < 1e-6
            i = int(im.name[6:12])
            np.testing.assert_array_equal(syn.source_frames[i][int(xy[1]), int(xy[0])], p.color)
            n += 1
    assert n > 100


def test_voxel_downsample_keeps_at_most_max_points_of_the_originals():
    rng = np.random.default_rng(0)
    n = 20000
    pts = MapPoints(rng.random((n, 3)), rng.integers(0, 255, (n, 3), dtype=np.uint8), np.zeros(n, np.int64),
                    np.arange(n), np.arange(n), rng.random(n).astype(np.float32))
    for cap in (1000, 100):  # the edge is bisected on a sample of 2 and of 20 points per wanted voxel
        out = voxel_downsample(pts, max_points=cap)
        assert cap / 2 < len(out) <= cap and out.voxel > 0
        np.testing.assert_array_equal(pts.xyz[out.u], out.xyz)  # each kept point is one of the originals
        keys = np.floor((out.xyz - pts.xyz.min(0)) / out.voxel).astype(int)
        assert len(np.unique(keys, axis=0)) == len(out)  # one point per voxel
    assert voxel_downsample(pts, max_points=n) is pts


def _run_cli(capsys, *args):
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err.strip().splitlines()


def test_refusals(tmp_path, capsys, monkeypatch):
    (tmp_path / "empty").mkdir()
    code, err = _run_cli(capsys, tmp_path / "empty", "--format", "nerfstudio", "--out", tmp_path / "o1")
    assert code == 2 and len(err) == 1 and "not an Online3R run folder" in err[0]

    nokf = tmp_path / "nokf"
    nokf.mkdir()
    (nokf / "summary.json").write_text(json.dumps({"frames": 3, "keyframes": 0}))
    code, err = _run_cli(capsys, nokf, "--format", "nerfstudio", "--out", tmp_path / "o2")
    assert code == 2 and len(err) == 1 and "no keyframe" in err[0]

    syn = make_run(tmp_path / "syn", n_frames=3)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "mine.txt").write_text("keep")
    code, err = _run_cli(capsys, syn.path, "--format", "nerfstudio", "--out", busy)
    assert code == 2 and "not empty" in err[0] and (busy / "mine.txt").exists()

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap raises ImportError
    code, err = _run_cli(capsys, syn.path, "--format", "colmap", "--out", tmp_path / "o3")
    assert code == 2 and len(err) == 1 and "pip install" in err[0] and not (tmp_path / "o3").exists()


def test_an_export_folder_can_be_written_again(tmp_path):
    syn = make_run(tmp_path, n_frames=3)
    out = tmp_path / "ns"
    for _ in range(2):
        assert main([str(syn.path), "--format", "nerfstudio", "--out", str(out), "--max-points", "300"]) == 0
    assert len(list((out / "images").iterdir())) == 1 and _transforms(out)["frames"][0]["frame_index"] == 0

