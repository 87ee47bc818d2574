"""Fault handling of online3r-app: dead workers, interrupts, truncated input, bad output folder, busy port, bad
checkpoint. Every case must end with a clear message and the documented exit code, never a traceback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from tests.app.helpers import HERE, REPO, cli, run_app, summary, tum_lines, wait_ready, write_config

SLOW = {"ONLINE3R_TEST_SLOW": "0.12"}  # seconds per tracked frame, so that faults land mid-run
SLOW_DOUBLES = {"tracker": "tests.app.app_doubles_slow", "backend": "tests.app.app_doubles_slow",
                "tuner": "tests.app.app_doubles_slow"}  # the same slowness for workers of the fork server


def _run_args(kitchen, out, cfg, n=60):
    return ["--dataset", str(kitchen), "--max-frames", str(n), "--predictor", "oracle", "--no-viewer",
            "--out", str(out), "--config", str(cfg)]


def _no_traceback(text):
    assert "Traceback" not in text, text


def _kill(role, sig, roles=("tracker", "backend", "ingest")):
    def act(out):
        pids = wait_ready(out, [*roles, role])
        time.sleep(1.5)
        os.kill(pids[role], sig)
    return act


@pytest.mark.slow
def test_kill_9_tuner_run_completes_with_warning(tmp_path, kitchen, capfd):
    out = tmp_path / "out"
    code = run_app(_run_args(kitchen, out, write_config(tmp_path / "c.yaml", modules=SLOW_DOUBLES)), env=SLOW,
                   during=_kill("tuner", signal.SIGKILL))
    err = capfd.readouterr().err
    assert code == 1, err  # the run goes on to its end, but a run in which a worker died never exits 0
    assert "tuner process died" in err and "last prompt" in err
    s = summary(out)
    assert s["frames"] == 60 and len(tum_lines(out / "trajectory.txt")) == 60
    assert any(f["role"] == "tuner" and not f["fatal"] for f in s["failures"])
    _no_traceback(err)


@pytest.mark.slow
@pytest.mark.parametrize("victim,sig", [("backend", signal.SIGTERM), ("tracker", signal.SIGKILL)])
def test_kill_backend_or_tracker_stops_with_outputs_and_exit_1(tmp_path, kitchen, victim, sig, capfd):
    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", modules=SLOW_DOUBLES)
    code = run_app(_run_args(kitchen, out, cfg), env=SLOW, during=_kill(victim, sig))
    err = capfd.readouterr().err
    assert code == 1, err
    assert f"{victim} process died" in err
    s = summary(out)
    assert 0 < s["frames"] < 60 and s["exit_code"] == 1
    assert len(tum_lines(out / "trajectory.txt")) == s["frames"]
    assert (out / "map.ply").exists() and s["keyframes"] >= 1
    _no_traceback(err)


@pytest.mark.slow
def test_sigint_writes_outputs_and_exits_130(tmp_path, kitchen):
    """Through the real console entry in its own process: SIGINT to the app only, as a terminal would send."""
    out = tmp_path / "out"
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), e.get("PYTHONPATH", "")])
    e.update(SLOW)
    p = subprocess.Popen([sys.executable, "-m", "app.cli", *_run_args(kitchen, out, write_config(tmp_path / "c.yaml"))],
                         cwd=REPO, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_ready(out, ["tracker", "backend", "ingest"])
        time.sleep(1.5)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=200)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    s = summary(out)
    assert 0 < s["frames"] < 60 and s["exit_code"] == 130 and "interrupted" in s["end_reason"]
    assert len(tum_lines(out / "trajectory.txt")) == s["frames"]
    _no_traceback(stderr)


@pytest.mark.slow
def test_sigterm_to_the_process_group_writes_outputs_and_exits_130(tmp_path, kitchen):
    """As `timeout` or a service manager stops a job: SIGTERM to the app and every worker at once. The workers
    must wait for the app's Shutdown instead of dying, so the run ends as cleanly as after Ctrl-C."""
    out = tmp_path / "out"
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), e.get("PYTHONPATH", "")])
    e.update(SLOW)
    p = subprocess.Popen([sys.executable, "-m", "app.cli", *_run_args(kitchen, out, write_config(tmp_path / "c.yaml"))],
                         cwd=REPO, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        wait_ready(out, ["tracker", "backend", "tuner", "ingest"])
        time.sleep(1.5)
        os.killpg(p.pid, signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=200)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, stderr
    s = summary(out)
    assert 0 < s["frames"] < 60 and s["exit_code"] == 130 and "SIGTERM" in s["end_reason"]
    assert not [f for f in s["failures"] if f["fatal"]], s["failures"]
    assert "process died" not in stderr, stderr
    assert len(tum_lines(out / "trajectory.txt")) == s["frames"]
    _no_traceback(stderr)


def _video(path, n=30, truncate=None):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(n):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, (2 * i) % 64] = 255
        w.write(img)
    w.release()
    if truncate:
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * truncate)])
    return path


@pytest.mark.slow
def test_truncated_video_clear_message_and_outputs(tmp_path, capfd):
    video = _video(tmp_path / "cut.avi", truncate=0.6)
    out = tmp_path / "out"
    code = run_app(["--video", str(video), "--predictor", "oracle", "--no-viewer", "--out", str(out),
                    "--config", str(write_config(tmp_path / "c.yaml"))])
    err = capfd.readouterr().err
    assert code == 0, err
    s = summary(out)
    assert 0 < s["frames"] < 30
    assert "truncated" in s["end_reason"] and "truncated" in err
    assert len(tum_lines(out / "trajectory.txt")) == s["frames"]
    _no_traceback(err)


def _main(args, capsys):
    """online3r-app in this process (bad-input paths stop before any worker starts)."""
    from app.cli import main

    code = main(args)
    err = capsys.readouterr().err
    _no_traceback(err)
    return code, err


def test_unwritable_out_is_exit_2(tmp_path, kitchen, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = _main(["--dataset", str(kitchen), "--predictor", "oracle", "--no-viewer", "--out",
                       str(blocker / "sub")], capsys)
    assert code == 2 and "output folder" in err


def test_port_in_use_is_exit_2(tmp_path, kitchen, capsys):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        code, err = _main(["--dataset", str(kitchen), "--predictor", "oracle", "--no-viewer", "--out",
                           str(tmp_path / "o"), "--bus", "tcp", "--bus-port", str(port), "--config",
                           str(write_config(tmp_path / "c.yaml"))], capsys)
    finally:
        s.close()
    assert code == 2 and "already in use" in err


@pytest.mark.parametrize("content", [None, b"", b"not a checkpoint at all, just text", b"\x10\x00\x00\x00\x00"
                                     b"\x00\x00\x00{broken json}"])
def test_missing_or_bad_checkpoint_is_exit_2(tmp_path, kitchen, content, capsys):
    ck = tmp_path / "net.pth"
    if content is not None:
        ck.write_bytes(content)
    code, err = _main(["--dataset", str(kitchen), "--checkpoint", str(ck), "--no-viewer", "--out",
                       str(tmp_path / "o")], capsys)
    assert code == 2 and "checkpoint" in err


@pytest.mark.parametrize("args,needle", [
    ([], "exactly one input"),
    (["--video", "/nonexistent.mp4"], "does not exist"),
    (["--dataset", "/nonexistent"], "does not exist"),
    (["--demo", "--video", "x.mp4"], "exactly one input"),
    (["--stride", "0", "--dataset", "."], "--stride"),
    (["--remote", "tuner", "--dataset", "."], "tcp bus"),
])
def test_bad_flags_are_exit_2(args, needle, capsys):
    code, err = _main(args + ["--no-viewer"], capsys)
    assert code == 2 and needle in err


def test_argparse_errors_are_exit_2():
    r = cli(["--tuning", "bogus"])
    assert r.returncode == 2 and "invalid choice" in r.stderr
    _no_traceback(r.stderr)


@pytest.mark.slow
def test_realtime_live_mode_drops_and_says_how_many(tmp_path, kitchen, capfd):
    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", modules=SLOW_DOUBLES, queue_size=1)
    code = run_app(_run_args(kitchen, out, cfg, n=40) + ["--realtime"],
                   env=SLOW)
    err = capfd.readouterr().err
    assert code == 0, err
    s = summary(out)
    dropped = s["workers"]["ingest"]["dropped"]
    assert dropped > 0 and s["frames"] + dropped == 40
    assert f"{dropped} frame(s) dropped" in err
    assert s["live"] is True
    _no_traceback(err)


@pytest.mark.parametrize("single", [True, False])
def test_checkpoint_that_is_not_mast3r_is_exit_2(tmp_path, kitchen, capfd, single):
    """A real torch file that is no MASt3R checkpoint passes the quick check; the tracker's load refuses it."""
    import torch

    ck = tmp_path / "other.pth"
    torch.save({"weights": torch.zeros(3)}, ck)
    args = ["--dataset", str(kitchen), "--max-frames", "3", "--checkpoint", str(ck), "--no-viewer", "--tuning",
            "off", "--out", str(tmp_path / "o"), "--config", str(write_config(tmp_path / "c.yaml", modules={}))]
    code = run_app(args + (["--single-process"] if single else []))
    err = capfd.readouterr().err
    assert code == 2, err
    assert "checkpoint" in err.lower()
    _no_traceback(err)


@pytest.mark.slow
def test_hung_tuner_is_noticed_by_heartbeats_and_killed(tmp_path, kitchen, capfd):
    """SIGSTOP: the process is alive but silent; after worker_timeout_s the app kills it and goes on."""
    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", modules=SLOW_DOUBLES, worker_timeout_s=5.0)
    code = run_app(_run_args(kitchen, out, cfg, n=80), env=SLOW, during=_kill("tuner", signal.SIGSTOP))
    err = capfd.readouterr().err
    assert code == 1, err  # the run reaches its end; a worker died, so it does not exit 0
    assert "tuner process sent nothing for 5 s" in err and "tuner process died" in err
    assert summary(out)["frames"] == 80
    _no_traceback(err)


@pytest.mark.slow
def test_single_process_sigint_writes_outputs_and_exits_130(tmp_path, kitchen, capfd):
    previous = signal.signal(signal.SIGINT, lambda *a: None)  # a late signal must not reach pytest
    try:
        out = tmp_path / "out"

        def interrupt(out_dir):
            deadline = time.monotonic() + 120
            while not (out_dir / "run.log").exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(2.0)
            os.kill(os.getpid(), signal.SIGINT)

        cfg = write_config(tmp_path / "c.yaml", modules=SLOW_DOUBLES)
        code = run_app(_run_args(kitchen, out, cfg) + ["--single-process"], env=SLOW,
                       during=interrupt)
    finally:
        signal.signal(signal.SIGINT, previous)
    err = capfd.readouterr().err
    assert code == 130, err
    s = summary(out)
    assert 0 < s["frames"] < 60 and s["exit_code"] == 130
    assert len(tum_lines(out / "trajectory.txt")) == s["frames"]
    _no_traceback(err)


@pytest.mark.slow
def test_a_backend_still_draining_at_the_deadline_is_asked_to_stop_and_reports(tmp_path, kitchen, capfd):
    """A backend that never finishes its queue at the end of the input is told to stop draining shortly before
    the stop deadline (app.runtime.DRAIN_CUT_S, at most half of it): it ends its step and sends its summary
    instead of being terminated; the run ends normally."""
    out = tmp_path / "out"
    endless = {role: "tests.app.app_doubles_endless" for role in ("tracker", "backend", "tuner")}
    cfg = write_config(tmp_path / "c.yaml", modules=endless, stop_timeout_s=4.0)
    code = run_app(_run_args(kitchen, out, cfg, n=20), env={})
    err = capfd.readouterr().err
    assert code == 0, err
    assert "still draining" in err and "did not stop" not in err
    s = summary(out)
    assert s["frames"] == 20 and s["workers"]["backend"]["endless"] is True
    assert s["workers"]["backend"]["solves"] >= 1
    _no_traceback(err)
