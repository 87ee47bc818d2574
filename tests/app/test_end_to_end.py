"""End to end on the bundled demo with the real components (frontend tracker, backend, tuner; oracle predictor):
every output file present and valid, single-process and multiprocess, and the two runs agree."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from app import demo
from evaluation.ply import read_ply
from tests.app.helpers import run_app, summary, tum_lines

N_FRAMES = 6


def _config(path, **runtime):
    """Real worker modules, the demo's native size, tuning on (the oracle's default is off) with a short schedule (2
    iterations per keyframe)."""
    rt = {"startup_timeout_s": 120.0, "stop_timeout_s": 60.0, **runtime}
    path.write_text(yaml.safe_dump({"runtime": rt, "tuning": {"mode": "full", "iters_per_keyframe": 2,
                                                                      "backlog": "fifo"}}))
    return path


def _check_outputs(out, *, frames):
    s = summary(out)
    assert s["predictor"] == "oracle" and s["frames"] == frames and s["keyframes"] >= 2
    traj = np.array(tum_lines(out / "trajectory.txt"))
    assert traj.shape == (frames, 8) and np.all(np.isfinite(traj))
    assert np.allclose(np.linalg.norm(traj[:, 4:8], axis=1), 1.0, atol=1e-6)
    kfs = np.array(tum_lines(out / "keyframes.txt"))
    assert kfs.shape == (s["keyframes"], 8)
    assert set(kfs[:, 0]) <= set(traj[:, 0])
    pts, cols = read_ply(out / "map.ply")
    assert len(pts) == s["map_points"] > 500 and cols.shape == (len(pts), 3)
    files = sorted((out / "keyframes").iterdir())
    assert len([f for f in files if f.suffix == ".png"]) == s["keyframes"] == s["keyframe_files"]
    npz = np.load(files[[f.suffix for f in files].index(".npz")])
    assert npz["pointmap"].ndim == 3 and npz["conf"].shape == npz["pointmap"].shape[:2]
    from safetensors.numpy import load_file

    prompt = load_file(str(out / "prompt.safetensors"))["prompt"]
    assert prompt.ndim == 3 and np.all(np.isfinite(prompt))
    assert s["tuning"]["steps"] == len(s["tuning_steps"]) >= 1
    assert all({"version", "step", "losses", "seconds"} <= set(t) for t in s["tuning_steps"])
    # the frontend issue's bound with the oracle: ATE below 1 % of the path length (and a few millimetres)
    assert s["trajectory_length"] > 0.05
    assert s["ate_rmse"] < max(0.01 * s["trajectory_length"], 0.005)
    assert (out / "run.log").stat().st_size > 0
    json.dumps(s)
    return s, traj


@pytest.mark.slow
def test_demo_end_to_end_single_and_multiprocess(tmp_path, capfd):
    if demo.demo_sequence() is None or demo.demo_checkpoint() is None:
        pytest.skip("the bundled demo sequence or network is not installed")
    cfg = _config(tmp_path / "c.yaml")
    single, multi = tmp_path / "single", tmp_path / "multi"
    base = ["--demo", "--no-viewer", "--stride", "5", "--max-frames", str(N_FRAMES), "--config", str(cfg)]
    assert run_app([*base, "--single-process", "--out", str(single)]) == 0, capfd.readouterr().err
    cap = capfd.readouterr()
    assert "ORACLE predictor" in cap.err and "ATE RMSE" in cap.out + cap.err
    s1, t1 = _check_outputs(single, frames=N_FRAMES)
    assert "disabled" not in s1["workers"]["backend"] and s1["workers"]["backend"]["keyframes_received"] >= 1
    assert run_app([*base, "--out", str(multi)]) == 0, capfd.readouterr().err
    s2, t2 = _check_outputs(multi, frames=N_FRAMES)
    for s in (s1, s2):  # keyframe arrays are held once, by the shared buffer (ipc.keyframe_reader)
        w = s["workers"]
        assert w["tracker"]["keyframes_shared"] == s["keyframes"] - 1  # the current keyframe stays private
        assert w["backend"]["keyframe_store"] == "shared buffer" and w["tuner"]["keyframes_held"] == 0
    assert {"app", "ingest", "tracker", "backend", "tuner"} <= set(s2["memory"])  # peaks per process
    assert all(30 << 20 < m["peak_private_bytes"] < 4 << 30 for m in s2["memory"].values()), s2["memory"]  # bytes
    # same frames and the oracle's poses: the two modes agree to well under the ATE bound
    assert np.array_equal(t1[:, 0], t2[:, 0])
    assert np.abs(t1[:, 1:4] - t2[:, 1:4]).max() < 0.01
