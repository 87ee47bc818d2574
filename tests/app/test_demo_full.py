"""The README's main command, the whole demo (150 frames) multiprocess with the default flags, ends by itself with
every frame: plainly, with a busy process competing for the CPU, and with a tracker slowed to 0.3 s per frame
(slower than any socket linger could wait for). Each run exits 0 with 150 poses, and ingestion's count of frames
sent equals the tracker's count received. With the oracle predictor the default tuning is off (said at the start)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml

from app import demo
from tests.app.helpers import run_app, summary, tum_lines

N_DEMO = 150


def _check(out, err):
    s = summary(out)
    assert s["exit_code"] == 0 and s["end_reason"] == "end of input", s["end_reason"]
    assert s["frames"] == N_DEMO and s["frames_sent"] == s["frames_received"] == N_DEMO
    assert s["frames_dropped"] == 0 and s["failures"] == []
    traj = np.array(tum_lines(out / "trajectory.txt"))
    assert traj.shape == (N_DEMO, 8) and np.isfinite(traj).all()
    assert s["workers"]["ingest"]["end_acknowledged"] and s["workers"]["tracker"]["received"] == N_DEMO
    # --demo tracks with the oracle, so tuning defaults to off, and the run says so in its first lines
    assert s["predictor"] == "oracle" and s["tuning_mode"] == "off" and "tuner" not in s["roles"]
    head = err.strip().splitlines()[:3]
    assert any("tuning is off by default with the oracle predictor" in ln for ln in head), head
    assert err.count("not trained well enough") == 1  # the demo's note, printed once
    assert s["ate_rmse"] < max(0.01 * s["trajectory_length"], 0.005)
    return s


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_full_demo_ends_by_itself_with_every_frame(tmp_path, capfd):
    if demo.demo_sequence() is None:
        pytest.skip("the bundled demo sequence is not installed")
    base = ["--demo", "--no-viewer"]
    # 1. plain
    out = tmp_path / "plain"
    assert run_app([*base, "--out", str(out)]) == 0, capfd.readouterr().err
    _check(out, capfd.readouterr().err)
    # 2. a busy process competing for the CPU for the whole run
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        out = tmp_path / "busy"
        code = run_app([*base, "--out", str(out)])
    finally:
        hog.kill()
        hog.wait()
    err = capfd.readouterr().err
    assert code == 0, err
    _check(out, err)
    # 3. the real tracker slowed to 0.3 s per frame (a test-double module wrapping frontend.worker)
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump({"runtime": {"worker_modules": {"tracker": "tests.app.slow_frontend_worker"}}}))
    out = tmp_path / "slow"
    code = run_app([*base, "--out", str(out), "--config", str(cfg)])
    err = capfd.readouterr().err
    assert code == 0, err
    s = _check(out, err)
    assert s["stage_seconds"]["tracker_total"] >= 0.3 * N_DEMO * 0.99  # the delay really was in the tracker
