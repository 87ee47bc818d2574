"""Outputs and the recorder: poses re-expressed after backend updates, TUM files, PLY, summary, ATE."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from app.metrics import associate, ate, umeyama_sim3
from app.outdir import OutputError, prepare_out_dir
from app.outputs import read_ply, write_outputs, write_ply
from app.recorder import RunRecorder
from geometry import sim3
from ipc.keyframe_buffer import KeyframeBuffer, default_layout
from ipc.schema import KeyframeAdded, PosesUpdated, PromptVersion, TrackingState, TuningStats, WorkerError


def _pose(x, s=1.0):
    return np.array([x, 0, 0, 0, 0, 0, 1, s], np.float64)


def _state(i, kf, T_kf_cam):
    return TrackingState(index=i, timestamp=float(i), state="tracking", T_world_cam=np.zeros(8), kf_id=kf,
                         T_kf_cam=T_kf_cam, is_keyframe=False, n_keyframes=1, timings={"net": 0.5})


def test_frame_poses_follow_backend_updates():
    rec = RunRecorder()
    rec.handle(KeyframeAdded(kf_id=0, frame_index=0, timestamp=0.0, T_world_cam=_pose(0.0)))
    rec.handle(_state(0, 0, _pose(0.0)))
    rec.handle(_state(1, 0, _pose(1.0)))
    rec.handle(PosesUpdated(version=1, kf_ids=np.array([0]), T_world_cam=_pose(10.0, 2.0)[None]))
    rec.handle(PosesUpdated(version=0, kf_ids=np.array([0]), T_world_cam=_pose(99.0)[None]))  # stale: ignored
    ts, poses = rec.frame_poses()
    np.testing.assert_allclose(poses[:, 0], [10.0, 12.0])  # t = s*R*t_rel + t_kf
    assert rec.stage_s["net"] == 1.0 and rec.poses_version == 1


def test_prepare_out_dir(tmp_path):
    d = prepare_out_dir(None, base=tmp_path / "runs")
    d2 = prepare_out_dir(None, base=tmp_path / "runs")
    assert d.is_dir() and d2.is_dir() and d != d2
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        prepare_out_dir(str(tmp_path / "f"))
    with pytest.raises(OutputError, match="cannot write"):
        prepare_out_dir(str(tmp_path / "f" / "sub"))


def test_ply_round_trip(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    rgb = np.random.default_rng(1).integers(0, 255, (100, 3)).astype(np.uint8)
    write_ply(tmp_path / "m.ply", xyz, rgb)
    a, b = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(a, xyz)
    np.testing.assert_array_equal(b, rgb)


def test_write_outputs_map_filters_confidence_and_uses_sim3(tmp_path):
    H, W = 4, 5
    kdir = tmp_path / "kf"
    kdir.mkdir()
    buf = KeyframeBuffer.create(kdir, fields=default_layout(height=H, width=W))
    conf = np.ones((H, W), np.float32)
    conf[0, :] = 5.0  # only the first row passes the 1.5 threshold
    buf.append(rgb=np.full((H, W, 3), 7, np.uint8), pointmap=np.ones((H, W, 3), np.float32), conf=conf, n_fused=1,
               frame_index=0, timestamp=0.0, intrinsics=np.zeros(4), T_world_cam=_pose(0.0))
    rec = RunRecorder()
    rec.handle(KeyframeAdded(kf_id=0, frame_index=0, timestamp=0.0, T_world_cam=_pose(0.0)))
    rec.handle(PosesUpdated(version=1, kf_ids=np.array([0]), T_world_cam=_pose(1.0, 2.0)[None]))
    for i in range(4):
        rec.handle(_state(i, 0, _pose(0.1 * i)))
    rec.handle(PromptVersion(version=3, prompt=np.ones((2, 3, 4), np.float32)))
    rec.handle(TuningStats(version=3, step=1, losses={"local": 0.2}, seconds=0.5))
    rec.handle(WorkerError(role="tuner", message="slow", fatal=False))
    gt_T = np.tile(np.eye(4), (4, 1, 1))
    gt_T[:, 0, 3] = [0.0, 0.1, 0.2, 0.3]
    s = write_outputs(tmp_path / "out", rec, keyframe_dir=str(kdir), conf_threshold=1.5,
                      ground_truth=(np.arange(4.0), gt_T), extra={"device": "cpu"})
    xyz, rgb = read_ply(tmp_path / "out" / "map.ply")
    assert len(xyz) == W and (rgb == 7).all()
    np.testing.assert_allclose(xyz, np.tile([3.0, 2.0, 2.0], (W, 1)))  # 2 * (1,1,1) + (1,0,0)
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(s))
    assert s["frames"] == 4 and s["keyframes"] == 1 and s["map_points"] == W and s["device"] == "cpu"
    assert s["prompt_versions"][0]["version"] == 3 and s["tuning"]["steps"] == 1
    assert s["failures"][0]["role"] == "tuner" and s["ate_rmse"] < 1e-9
    assert s["trajectory_length"] == pytest.approx(0.3)
    from safetensors.numpy import load_file

    assert load_file(str(tmp_path / "out" / "prompt.safetensors"))["prompt"].shape == (2, 3, 4)
    npz = np.load(tmp_path / "out" / "keyframes" / "000000.npz")
    assert npz["pointmap"].shape == (H, W, 3)
    buf.unlink()


def test_ate_matches_a_known_similarity():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(50, 3))
    q = torch.tensor([0.1, 0.2, 0.3, 0.9], dtype=torch.float64)
    R = sim3.quat_to_rotmat(q / q.norm())
    est = (2.5 * gt @ R.numpy().T) + np.array([1.0, -2.0, 3.0])
    res = ate(np.arange(50.0), est, np.arange(50.0) + 0.001, gt)
    assert res is not None and res.ate_rmse < 1e-9 and res.scale == pytest.approx(0.4) and res.n_matched == 50
    Rr, t, s = umeyama_sim3(gt, est)
    np.testing.assert_allclose(Rr, R.numpy(), atol=1e-9)
    ie, ig = associate(np.array([0.0, 5.0, 10.0]), np.array([0.004, 9.995]), max_diff=0.01)
    assert ie.tolist() == [0, 2] and ig.tolist() == [0, 1]
    assert ate(np.arange(2.0), est[:2], np.arange(2.0), gt[:2]) is None


def test_outputs_survive_a_slot_left_locked_by_a_dead_writer(tmp_path):
    H, W = 3, 4
    kdir = tmp_path / "kf"
    kdir.mkdir()
    buf = KeyframeBuffer.create(kdir, fields=default_layout(height=H, width=W))
    buf.append(rgb=np.zeros((H, W, 3), np.uint8), pointmap=np.ones((H, W, 3), np.float32),
               conf=np.full((H, W), 9.0, np.float32), n_fused=1, frame_index=0, timestamp=0.0,
               intrinsics=np.zeros(4), T_world_cam=_pose(0.0))
    buf._chunk(0).arrays["seq:tracker"][0] += 1  # as if the tracker died inside a write
    rec = RunRecorder()
    rec.handle(KeyframeAdded(kf_id=0, frame_index=0, timestamp=0.0, T_world_cam=_pose(0.0)))
    rec.handle(_state(0, 0, _pose(0.0)))
    import app.outputs as outputs_mod

    s = outputs_mod.write_outputs(tmp_path / "out", rec, keyframe_dir=str(kdir), conf_threshold=1.5,
                                  ground_truth=None, extra={})
    assert s["map_points"] == H * W
    buf.unlink()
