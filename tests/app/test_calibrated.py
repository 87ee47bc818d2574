"""``--calibrated`` reaches every component with a calibrated mode: the tracker and the backend (its global solve and
its relocalisation share one solver config). A calibrated run whose source has no intrinsics is refused at the
start. Real tracker and backend on the bundled demo (oracle predictor), tuning off, a few frames."""

from __future__ import annotations

import pytest
import yaml

from app import demo
from tests.app.helpers import run_app, summary

N_FRAMES = 24
"""Enough for two keyframes (so the backend solves at least once)."""


def _config(path):
    # one tracker thread (two on a busy 2-core machine are several times slower) and a short frame queue keep the
    # multiprocess tracker close behind ingestion
    rt = {"startup_timeout_s": 120.0, "stop_timeout_s": 60.0, "tracker_threads": 1, "queue_size": 2}
    path.write_text(yaml.safe_dump({"runtime": rt}))
    return path


@pytest.fixture
def demo_seq():
    seq = demo.demo_sequence()
    if seq is None:
        pytest.skip("the bundled demo sequence is not installed")
    return seq


@pytest.mark.slow
@pytest.mark.parametrize("single", [False, True], ids=["multiprocess", "single-process"])
def test_calibrated_run_solves_the_backend_with_pixel_and_log_depth_residuals(tmp_path, demo_seq, single, capfd):
    out = tmp_path / "out"
    args = ["--demo", "--calibrated", "--no-viewer", "--tuning", "off", "--max-frames", str(N_FRAMES),
            "--out", str(out), "--config", str(_config(tmp_path / "c.yaml"))]
    assert run_app(args + (["--single-process"] if single else [])) == 0, capfd.readouterr().err
    s = summary(out)
    backend = s["workers"]["backend"]
    assert backend["solves"] >= 1
    assert backend["residuals"] == "pixel+log-depth"
    assert backend["solves_by_residuals"] == {"pixel+log-depth": backend["solves"]}
    assert s["worker_info"]["backend"]["config"]["backend"]["solver"]["use_calib"] is True
    assert s["worker_info"]["tracker"]["config"]["frontend"]["use_calib"] is True


@pytest.mark.slow
def test_uncalibrated_run_solves_with_ray_residuals(tmp_path, demo_seq, capfd):
    out = tmp_path / "out"
    args = ["--demo", "--uncalibrated", "--no-viewer", "--tuning", "off", "--max-frames", str(N_FRAMES),
            "--single-process", "--out", str(out), "--config", str(_config(tmp_path / "c.yaml"))]
    assert run_app(args) == 0, capfd.readouterr().err
    backend = summary(out)["workers"]["backend"]
    assert backend["solves"] >= 1 and backend["residuals"] == "ray+distance"


@pytest.mark.parametrize("single", [False, True], ids=["multiprocess", "single-process"])
def test_calibrated_run_without_intrinsics_is_refused_at_the_start(tmp_path, demo_seq, single, capfd):
    out = tmp_path / "out"
    args = ["--video", str(demo_seq / "video.mp4"), "--calibrated", "--no-viewer", "--tuning", "off",
            "--max-frames", "3", "--out", str(out), "--config", str(_config(tmp_path / "c.yaml"))]
    code = run_app(args + (["--single-process"] if single else []))
    err = capfd.readouterr().err
    assert code == 2
    lines = [x for x in err.splitlines() if "error" in x]
    assert len(lines) == 1 and "--calibrated" in lines[0] and "intrinsics" in lines[0] and "--calib" in lines[0]
    assert not (out / "summary.json").exists()  # refused before any worker started


def test_calibrated_camera_without_calib_file_is_refused(tmp_path, capfd):
    code = run_app(["--camera", "0", "--calibrated", "--no-viewer",
                    "--out", str(tmp_path / "out")])
    assert code == 2
    assert "--calib" in capfd.readouterr().err
