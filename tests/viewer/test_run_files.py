import json

import numpy as np
import pytest

from tests.viewer.conftest import synthetic_keyframe
from viewer.errors import ViewerError
from viewer.ply import ply_bytes
from viewer.run_files import read_run


def _write_kf(kdir, kf):
    import cv2

    kdir.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(kdir / f"{kf.kf_id:06d}.png"), kf.rgb[..., ::-1])
    np.savez(kdir / f"{kf.kf_id:06d}.npz", pointmap=kf.points_cam, conf=kf.conf, T_world_cam=kf.T_world_cam,
             timestamp=np.float64(0), frame_index=np.int64(kf.frame_index))


def test_reads_real_keyframes_trajectory_and_summary(redkitchen_run):
    run = read_run(redkitchen_run)
    assert [k.kf_id for k in run.keyframes] == list(range(10))
    kf = run.keyframes[3]
    assert kf.points_cam.shape == (192, 256, 3) and kf.rgb.shape == (192, 256, 3) and kf.frame_index == 75
    assert run.trajectory.shape == (250, 3)
    np.testing.assert_allclose(run.trajectory[75], kf.T_world_cam[:3], atol=1e-6)
    s = run.stats
    assert (s.frames, s.keyframes, s.backend_iterations, s.prompt_version, s.status) == (250, 10, 0, 0, "finished")
    assert run.tuning == [] and run.notes == []


def test_synthetic_run_with_full_tuning_history_and_missing_files(tmp_path):
    kfs = [synthetic_keyframe(i) for i in range(2)]
    for kf in kfs:
        _write_kf(tmp_path / "keyframes", kf)
    (tmp_path / "keyframes" / "000001.png").unlink()  # a lost image: grey cloud, still drawn
    (tmp_path / "summary.json").write_text(json.dumps(
        {"frames": 9, "fps": 7.5, "backend_solves": 4, "prompt_versions": [{"version": 1}, {"version": 3}],
         "tuning_steps": [{"version": i, "step": i, "losses": {"local": 1.0 / i}} for i in (1, 2, 3)]}))
    run = read_run(tmp_path)
    assert len(run.keyframes) == 2 and np.all(run.keyframes[1].rgb == 160)
    np.testing.assert_array_equal(run.keyframes[0].rgb, kfs[0].rgb)
    assert [t.prompt_version for t in run.tuning] == [1, 2, 3]
    assert (run.stats.fps, run.stats.backend_iterations, run.stats.prompt_version) == (7.5, 4, 3)
    assert any("trajectory" in n for n in run.notes)


def test_map_ply_only(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    (tmp_path / "map.ply").write_bytes(ply_bytes(pts, np.zeros((100, 3), np.uint8)))
    run = read_run(tmp_path)
    assert len(run.keyframes) == 1 and run.keyframes[0].points_cam.shape == (1, 100, 3)
    assert any("map.ply" in n for n in run.notes)


def test_bad_folders(tmp_path):
    with pytest.raises(ViewerError, match="not a folder"):
        read_run(tmp_path / "nope")
    with pytest.raises(ViewerError, match="no keyframes"):
        read_run(tmp_path)
    (tmp_path / "keyframes").mkdir()
    (tmp_path / "keyframes" / "000000.npz").write_bytes(b"garbage")
    with pytest.raises(ViewerError, match="cannot read keyframe file"):
        read_run(tmp_path)
