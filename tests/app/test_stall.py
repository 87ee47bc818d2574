"""No silent stall: a tracker that waits forever (alive, heartbeating, consuming nothing) ends the run within
seconds with exit 1, the outputs written and the waiting processes named in run.log."""

from __future__ import annotations

import re
import time
from datetime import datetime

import pytest

from tests.app.helpers import run_app, summary, tum_lines, write_config
from tests.app.stall_doubles import STOP_AFTER

N_FRAMES = 40
STALL_S = 10.0  # the default runtime.stall_timeout_s


def _log_time(log: str, needle: str) -> datetime:
    line = next(ln for ln in log.splitlines() if needle in ln)
    return datetime.strptime(" ".join(line.split()[:2]), "%Y-%m-%d %H:%M:%S,%f")


def _run(tmp_path, kitchen, module):
    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", modules={"tracker": module, "backend": "tests.app.app_doubles"},
                       tuning="off", queue_size=4)
    t0 = time.monotonic()
    code = run_app(["--dataset", str(kitchen), "--max-frames", str(N_FRAMES), "--predictor", "oracle",
                    "--no-viewer", "--out", str(out), "--config", str(cfg)])
    return code, out, time.monotonic() - t0


def _check_written(out, *, frames):
    s = summary(out)
    assert s["exit_code"] == 1 and "stalled" in s["end_reason"]
    assert s["frames"] == frames and len(tum_lines(out / "trajectory.txt")) == frames
    assert (out / "map.ply").exists() and (out / "keyframes.txt").exists() and s["keyframes"] >= 1
    assert any(f["role"] == "pipeline" and f["fatal"] and "stalled" in f["message"] for f in s["failures"])
    return s


@pytest.mark.slow
def test_tracker_that_stops_consuming_is_a_stall_exit_1(tmp_path, kitchen, capfd):
    code, out, wall = _run(tmp_path, kitchen, "tests.app.stall_doubles")
    err = capfd.readouterr().err
    assert code == 1, err
    assert "Traceback" not in err and "the pipeline stalled" in err
    s = _check_written(out, frames=STOP_AFTER)
    assert s["frames_received"] == STOP_AFTER and s["frames_sent"] > STOP_AFTER  # frames were stuck in the queue
    log = (out / "run.log").read_text()
    # the waiting processes and what they wait for, in the log
    assert re.search(r"the tracker has been waiting for frames \(received 10 frames\) while ingestion is blocked "
                     r"on a full frame queue \(sent \d+ frames\)", log), log[-3000:]
    assert re.search(r"ingest: blocked on a full frame queue", log) and re.search(r"tracker: waiting for frames", log)
    waited = (_log_time(log, "the pipeline stalled") - _log_time(log, "stall double: stopped reading")).total_seconds()
    assert STALL_S <= waited < 30.0, waited
    assert wall < 120.0


@pytest.mark.slow
def test_end_of_stream_never_acknowledged_is_a_stall_exit_1(tmp_path, kitchen, capfd):
    code, out, _ = _run(tmp_path, kitchen, "tests.app.stall_doubles_end")
    err = capfd.readouterr().err
    assert code == 1, err
    _check_written(out, frames=N_FRAMES)
    log = (out / "run.log").read_text()
    assert re.search(r"while ingestion is waiting for the tracker to acknowledge the end of stream \(sent 40 frames",
                     log), log[-3000:]
    waited = (_log_time(log, "the pipeline stalled") - _log_time(log, "stall double: swallowed")).total_seconds()
    assert STALL_S <= waited < 30.0, waited


def test_replay_that_lost_a_frame_is_an_internal_error_with_outputs(tmp_path, kitchen, capfd):
    code, out, _ = _run(tmp_path, kitchen, "tests.app.stall_doubles_lose")
    err = capfd.readouterr().err
    assert code == 1, err
    s = summary(out)
    assert s["exit_code"] == 1 and s["end_reason"] == f"frames lost: ingestion sent {N_FRAMES} frame(s), the " \
        f"tracker received {N_FRAMES - 1}"
    assert (s["frames_sent"], s["frames_received"]) == (N_FRAMES, N_FRAMES - 1)
    assert s["frames"] == N_FRAMES - 1 and len(tum_lines(out / "trajectory.txt")) == N_FRAMES - 1
    assert (out / "map.ply").exists() and "frames lost" in err and "Traceback" not in err
