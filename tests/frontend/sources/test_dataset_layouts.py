"""TUM, 7-Scenes, NRGBD and EuRoC readers on small generated files, including their bad-input cases."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frontend.sources import SourceError, open_source
from frontend.sources.euroc import EurocSource
from frontend.sources.nrgbd import NrgbdSource
from frontend.sources.sevenscenes import SevenScenesSource
from frontend.sources.tum import FREIBURG_INTRINSICS, TumSource, freiburg_number

H, W = 24, 32


def _rgb(seed):
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _pose(k):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.1 * k, 0.02 * k]).as_matrix()
    T[:3, 3] = [0.1 * k, -0.05 * k, 0.2]
    return T


def _make_tum(root, n=5, *, shuffle=False, bad_line=False):
    root.mkdir(parents=True)
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], [], ["# ground truth"]
    for k in range(n):
        t = 100.0 + 0.1 * k
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), _rgb(k)[:, :, ::-1])
        d = np.full((H, W), 5000 * (1 + k), np.uint16)  # (1 + k) metres
        d[0, 0] = 0
        cv2.imwrite(str(root / "depth" / f"{t + 0.005:.6f}.png"), d)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        T = _pose(k)
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        gt_lines.append(f"{t + 0.003:.4f} " + " ".join(f"{v:.9f}" for v in [*T[:3, 3], *q]))
    if shuffle:
        rgb_lines = [rgb_lines[0], *reversed(rgb_lines[1:])]
        rgb_lines.append(rgb_lines[1])  # a repeated line
    if bad_line:
        rgb_lines.insert(2, "garbage-without-a-path")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


def test_tum_layout(tmp_path):
    root = _make_tum(tmp_path / "rgbd_dataset_freiburg1_desk")
    src = open_source(root)
    assert isinstance(src, TumSource)
    recs = list(src)
    assert [r.timestamp for r in recs] == pytest.approx([100.0 + 0.1 * k for k in range(5)])
    for k, r in enumerate(recs):
        np.testing.assert_array_equal(r.rgb, _rgb(k))
        assert r.depth[0, 0] == 0.0 and r.depth[5, 5] == pytest.approx(1.0 + k)
        np.testing.assert_allclose(r.T_world_cam, _pose(k), atol=1e-8)
    assert recs[0].intrinsics == FREIBURG_INTRINSICS[1].resized(width=W, height=H)  # fr1, scaled to the images
    assert recs[0].intrinsics.has_distortion
    und = next(iter(open_source(root, undistort=True)))
    assert not und.intrinsics.has_distortion


def test_tum_out_of_order_and_malformed(tmp_path, caplog):
    root = _make_tum(tmp_path / "seq", shuffle=True, bad_line=True)
    with caplog.at_level(logging.WARNING):
        src = open_source(root)
        ts = [r.timestamp for r in src]
    assert ts == pytest.approx([100.0 + 0.1 * k for k in range(5)])
    assert "not increasing" in caplog.text and "malformed line" in caplog.text
    assert src.native_intrinsics is None  # no freiburg in the name


def test_tum_missing_files_and_gt_gaps(tmp_path):
    root = _make_tum(tmp_path / "fr3_x")
    assert freiburg_number(root) == 3
    (root / "depth.txt").unlink()
    (root / "rgb" / "100.200000.png").unlink()
    src = open_source(root)
    recs = list(src)
    assert len(recs) == 4 and src.skipped == 1 and all(r.depth is None for r in recs)
    (root / "groundtruth.txt").write_text("100.0 1 2 3 0 0 0\n")
    with pytest.raises(SourceError, match="expected 8 values"):
        open_source(root)
    (root / "groundtruth.txt").write_text("50.0 1 2 3 0 0 0 1\n")  # far from every frame
    assert all(r.T_world_cam is None for r in open_source(root))
    (root / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(SourceError, match="lists no frames"):
        open_source(root)


def test_tum_calibration_txt(tmp_path):
    root = _make_tum(tmp_path / "eth3d_like")
    (root / "calibration.txt").write_text("20 21 15.5 11.5\n")
    intr = next(iter(open_source(root))).intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (20, 21, 15.5, 11.5, W, H)


def _make_7scenes(root, numbers):
    seq = root / "seq-02"
    seq.mkdir(parents=True)
    for k, n in enumerate(numbers):
        cv2.imwrite(str(seq / f"frame-{n:06d}.color.png"), _rgb(k)[:, :, ::-1])
        d = np.full((H, W), 1500, np.uint16)
        d[1, 1] = 65535
        cv2.imwrite(str(seq / f"frame-{n:06d}.depth.png"), d)
        np.savetxt(seq / f"frame-{n:06d}.pose.txt", _pose(k))
    return seq


def test_7scenes_layout_with_gaps(tmp_path):
    seq = _make_7scenes(tmp_path / "chess", [0, 1, 5, 12])
    (seq / "frame-000005.pose.txt").write_text("inf " * 16)
    (seq / "frame-000012.pose.txt").unlink()
    src = open_source(tmp_path / "chess")
    assert isinstance(src, SevenScenesSource) and src.sequence == seq
    recs = list(src)
    assert [r.timestamp for r in recs] == [0.0, 1.0, 5.0, 12.0]
    assert recs[0].depth[1, 1] == 0.0 and recs[0].depth[2, 2] == pytest.approx(1.5)
    np.testing.assert_allclose(recs[1].T_world_cam, _pose(1))
    assert recs[2].T_world_cam is None and recs[3].T_world_cam is None
    ts, T = src.ground_truth()
    assert list(ts) == [0.0, 1.0] and T.shape == (2, 4, 4)
    assert recs[0].intrinsics.fx == 585.0 * W / 640  # the usual 585 px at 640x480, scaled to the images
    (tmp_path / "chess" / "camera-intrinsics.txt").write_text("30 0 16\n0 30 12\n0 0 1\n")
    intr = next(iter(open_source(seq))).intrinsics
    assert (intr.fx, intr.cx, intr.width) == (30.0 * W / 640, 16.0 * W / 640, W)  # file is for 640x480; scaled


def test_7scenes_errors(tmp_path):
    (tmp_path / "scene" / "seq-01").mkdir(parents=True)
    with pytest.raises(SourceError, match="no 7-Scenes frames"):
        SevenScenesSource(tmp_path / "scene")
    seq = _make_7scenes(tmp_path / "dup", [3])
    cv2.imwrite(str(seq / "frame-000003.color.jpg"), _rgb(0))
    with pytest.raises(SourceError, match="two colour files"):
        open_source(seq)


def _make_nrgbd(root, n=3):
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    lines = []
    for k in range(n):
        cv2.imwrite(str(root / "images" / f"img{k}.png"), _rgb(k)[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / f"depth{k}.png"), np.full((H, W), 2000, np.uint16))
        T = np.full((4, 4), np.nan) if k == 1 else _pose(k)
        lines += [" ".join(f"{v:.9f}" for v in row) for row in T]
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    (root / "focal.txt").write_text("40.0\n")
    return root


def test_nrgbd_layout(tmp_path):
    root = _make_nrgbd(tmp_path / "breakfast_room")
    src = open_source(root)
    assert isinstance(src, NrgbdSource)
    recs = list(src)
    assert [r.timestamp for r in recs] == [0.0, 1.0, 2.0]
    # OpenGL -> OpenCV: columns y and z flip sign
    np.testing.assert_allclose(recs[2].T_world_cam, _pose(2) @ np.diag([1.0, -1, -1, 1]), atol=1e-8)
    assert recs[1].T_world_cam is None
    assert recs[0].depth[3, 3] == pytest.approx(2.0)
    intr = recs[0].intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (40.0, 40.0, (W - 1) / 2, (H - 1) / 2)
    (root / "poses.txt").write_text("1 2 3\n")
    with pytest.raises(SourceError, match="expected 4 numbers"):
        open_source(root)


def _make_euroc(root, n=4):
    cam = root / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    lines = ["#timestamp [ns],filename"]
    for k in range(n):
        ns = 1403636579763555584 + k * 50_000_000
        cv2.imwrite(str(cam / "data" / f"{ns}.png"), _rgb(k)[:, :, 0])  # grayscale
        lines.append(f"{ns},{ns}.png")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    (cam / "sensor.yaml").write_text(
        "%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.1, 0.0, 1.0, 0.0, "
        "0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\nrate_hz: 20\nresolution: [32, 24]\ncamera_model: pinhole\n"
        "intrinsics: [20.0, 20.5, 15.2, 11.8]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [-0.28, 0.07, 0.0002, 0.00002]\n")
    gt = root / "mav0" / "state_groundtruth_estimate0"
    gt.mkdir()
    rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"]
    for k in range(n):
        ns = 1403636579763555584 + k * 50_000_000 + 1000
        rows.append(f"{ns},{k * 1.0},0,0,1,0,0,0")
    (gt / "data.csv").write_text("\n".join(rows) + "\n")
    return root


def test_euroc_layout(tmp_path):
    root = _make_euroc(tmp_path / "MH_01_easy")
    src = open_source(root)
    assert isinstance(src, EurocSource)
    recs = list(src)
    assert [r.timestamp for r in recs] == pytest.approx([1403636579.763555584 + 0.05 * k for k in range(4)],
                                                        abs=1e-6)
    assert recs[0].rgb.shape == (H, W, 3)
    assert not recs[0].intrinsics.has_distortion  # always undistorted
    np.testing.assert_allclose(recs[2].T_world_cam[:3, 3], [2.1, 0.0, 0.0])  # body pose composed with T_BS
    assert src.ground_truth()[1].shape == (4, 4, 4)
    assert isinstance(open_source(root / "mav0"), EurocSource)


def test_empty_dataset_names_the_real_flag(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="empty or holds no known layout") as info:
        open_source(tmp_path / "empty")
    assert "--dataset-format" in str(info.value)
