"""The viewer outlives an interactive run (``viewer.keep``): in a terminal the run ends as always (outputs, summary),
then the viewer keeps serving the final map until Ctrl-C, which ends the finished run with exit code 0. Runs that
are not interactive end at once. Every run's last line names ``online3r-view OUTDIR``."""

from __future__ import annotations

import os
import re
import select
import signal
import subprocess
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
    # stdin, stdout and stderr on a pseudo-terminal; the child in its own process group, which a terminal's Ctrl-C
    # signals as a whole
    fd, tty = os.openpty()
    p = subprocess.Popen(args, cwd=REPO, env=env, stdin=tty, stdout=tty, stderr=tty, process_group=0)
    os.close(tty)
    buf = bytearray()
    try:
        url = _read_until(fd, KEEP, buf, timeout=240).group(1)
        assert summary(out)["exit_code"] == 0  # the outputs are written before the viewer waits
        assert p.poll() is None  # still running: serving
        with urllib.request.urlopen(url, timeout=20) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        os.killpg(p.pid, signal.SIGINT)  # Ctrl-C: SIGINT to the terminal's foreground process group
        code = p.wait(timeout=60)
        _drain(fd, buf)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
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
