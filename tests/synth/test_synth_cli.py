"""``online3r-synth``: the written TUM layout reads back with exact depth, poses and intrinsics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from evaluation.ply import read_ply
from evaluation.reconstruction import reconstruction_metrics
from frontend.sources import open_source
from frontend.sources.tum import TumSource
from synth.cli import main


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    assert main(["--out", str(out), "--frames", "12", "--seed", "2", "--family", "office", "--width", "64",
                 "--height", "48", "--loop"]) == 0
    return out


def test_layout_reads_back(sequence):
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "calibration.yaml", "video.mp4", "gt.ply",
                 "scene.yaml"):
        assert (sequence / name).is_file(), name
    src = open_source(sequence)
    assert isinstance(src, TumSource)
    recs = list(src)
    assert len(recs) == 12
    assert [r.timestamp for r in recs] == pytest.approx([k / 30 for k in range(12)], abs=1e-6)
    r = recs[3]
    assert r.rgb.shape == (48, 64, 3) and r.depth is not None and r.T_world_cam is not None
    assert r.intrinsics.width == 64 and not r.intrinsics.has_distortion
    # the written depth (1/5000 m steps) matches a fresh render
    from synth import PathOptions, build_scene, camera_path, default_intrinsics, render

    scene = build_scene(seed=2, family="office")
    poses = camera_path(scene, seed=2, options=PathOptions(n_frames=12, loop=True))
    np.testing.assert_allclose(r.T_world_cam, poses[3], atol=1e-8)
    fresh = render(scene, T_world_cam=poses[3], intrinsics=default_intrinsics(64, 48))
    np.testing.assert_allclose(r.depth, fresh.depth, atol=1.1 / 5000)
    np.testing.assert_array_equal(r.rgb, fresh.rgb)
    assert yaml.safe_load((sequence / "scene.yaml").read_text())["family"] == "office"


def test_video_and_cloud(sequence):
    cap = cv2.VideoCapture(str(sequence / "video.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 12
    pts, cols = read_ply(sequence / "gt.ply")
    assert len(pts) > 100 and cols is not None
    # the cloud lies on the rendered surfaces: every frame's back-projected depth is within a voxel or two of it
    from geometry.camera import depth_to_points

    rec = next(iter(open_source(sequence, start=7)))
    import torch

    p = depth_to_points(torch.as_tensor(rec.depth, dtype=torch.float64), rec.intrinsics).reshape(-1, 3).numpy()
    p = p[::7] @ rec.T_world_cam[:3, :3].T + rec.T_world_cam[:3, 3]
    m = reconstruction_metrics(p, pts)
    assert m.accuracy < 0.03 and m.accuracy_inliers > 0.99


def test_bad_arguments(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "x"), "--family", "castle"]) == 2
    assert "unknown scene family" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--frames", "0"]) == 2
    assert main([]) == 2
    (tmp_path / "file").write_text("")
    assert main(["--out", str(tmp_path / "file"), "--frames", "2"]) == 2
    with pytest.raises(SystemExit) as e:
        main(["--frames", "many"])
    assert e.value.code == 2
    assert main(["--list-families"]) == 0
    assert "neon" in capsys.readouterr().out
