"""The viewer outlives an interactive run (``viewer.keep``): in a terminal the run ends as always (outputs, summary),
then the viewer keeps serving the final map until Ctrl-C, which ends the finished run with exit code 0. Runs that
are not interactive end at once. Every run's last line names ``online3r-view OUTDIR``."""

from __future__ import annotations

import os
import pty
import re
import select
import signal
import sys
import time
import urllib.request

import pytest

from app import demo, keep_viewer
from app.config import config_from_dict
from tests.app.helpers import HERE, REPO, summary, write_config

KEEP = re.compile(r"the viewer keeps serving the final map at (http://127\.0\.0\.1:\d+/) until Ctrl-C")


def _read_until(fd: int, pattern: re.Pattern, buf: bytearray, timeout: float) -> re.Match:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = pattern.search(buf.decode(errors="replace"))
        if m:
            return m
        ready, _, _ = select.select([fd], [], [], 0.5)
        if ready:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # EIO: the child closed the terminal
                chunk = b""
            if not chunk:
                break
            buf.extend(chunk)
    raise AssertionError(f"{pattern.pattern!r} never appeared; the terminal showed:\n{buf.decode(errors='replace')}")


def _drain(fd: int, buf: bytearray) -> None:
    while True:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if not ready:
            return
        try:
            chunk = os.read(fd, 65536)
        except OSError:
            return
        if not chunk:
            return
        buf.extend(chunk)


def _wait(pid: int, timeout: float) -> int | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        time.sleep(0.1)
    return None


@pytest.mark.slow
def test_in_a_terminal_the_viewer_serves_the_final_map_until_ctrl_c(tmp_path):
    if demo.demo_sequence() is None:
        pytest.skip("the bundled demo sequence is not installed")
    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", tuning="off")  # test doubles for tracker and backend, the real viewer
    args = [sys.executable, "-m", "app.cli", "--demo", "--max-frames", "6", "--viewer-port", "0", "--out", str(out),
            "--config", str(cfg)]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")])
    pid, fd = pty.fork()  # the child's stdin, stdout and stderr are the terminal, its controlling terminal
    if pid == 0:
        try:
            os.chdir(REPO)
            os.execve(sys.executable, args, env)
        finally:
            os._exit(127)
    buf = bytearray()
    code = None
    try:
        url = _read_until(fd, KEEP, buf, timeout=240).group(1)
        assert summary(out)["exit_code"] == 0  # the outputs are written before the viewer waits
        assert _wait(pid, 0.5) is None  # still running: serving
        with urllib.request.urlopen(url, timeout=20) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        os.write(fd, b"\x03")  # Ctrl-C, as the terminal's user types it (SIGINT to the foreground group)
        code = _wait(pid, 60)
        _drain(fd, buf)
    finally:
        if code is None:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        os.close(fd)
    text = buf.decode(errors="replace")
    assert code == 0, text
    assert "Traceback" not in text, text
    lines = [ln for ln in text.replace("\r", "").splitlines() if ln.strip() and ln.strip() != "^C"]
    assert lines[-1] == f"online3r: to look at this run again: online3r-view {out}", text


def test_keep_only_after_a_finished_run_with_the_viewer_and_by_default_only_in_a_terminal(monkeypatch):
    cfg = config_from_dict({"source": {"demo": True}})
    monkeypatch.setattr(keep_viewer, "interactive", lambda: True)
    assert keep_viewer.should_keep(cfg, roles=["tracker", "viewer"], code=0)
    assert not keep_viewer.should_keep(cfg, roles=["tracker"], code=0)  # --no-viewer, or a remote viewer
    assert not keep_viewer.should_keep(cfg, roles=["tracker", "viewer"], code=130)  # interrupted: end
    assert not keep_viewer.should_keep(cfg, roles=["tracker", "viewer"], code=1)
    cfg.viewer.keep = False  # --no-viewer-keep
    assert not keep_viewer.should_keep(cfg, roles=["tracker", "viewer"], code=0)
    monkeypatch.setattr(keep_viewer, "interactive", lambda: False)
    cfg.viewer.keep = None  # not a terminal: end at once
    assert not keep_viewer.should_keep(cfg, roles=["tracker", "viewer"], code=0)
    cfg.viewer.keep = True  # --viewer-keep
    assert keep_viewer.should_keep(cfg, roles=["tracker", "viewer"], code=0)
    assert keep_viewer.live_port({"viewer": {"url": "http://127.0.0.1:8093/"}}, 8080) == 8093
    assert keep_viewer.live_port({}, 8080) == 8080
