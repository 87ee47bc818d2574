"""The app's hold of the run start until a browser opens the viewer (``viewer.wait_for_browser_s``)."""

from __future__ import annotations

import pytest

from app.config import ConfigError, RunConfig
from app.lifecycle import EXIT_INTERRUPTED, StopFlag
from app.recorder import RunRecorder
from app.runtime import _wait_for_browser
from ipc.schema import Control


class FakeBus:
    """Hands out queued messages, then nothing."""

    def __init__(self, messages):
        self.messages = list(messages)

    def recv(self, timeout_s):  # noqa: ARG002
        return self.messages.pop(0) if self.messages else None


def test_the_viewers_start_request_ends_the_wait(capsys):
    bus = FakeBus([Control(tuning=True), Control(paused=False)])
    assert _wait_for_browser(bus, {}, RunRecorder(), StopFlag(), timeout_s=30.0) is None
    assert not bus.messages  # it returned at the start request, not at the timeout
    assert "waiting up to 30 s for a browser" in capsys.readouterr().out


def test_no_browser_means_the_run_starts_after_the_timeout(capsys):
    assert _wait_for_browser(FakeBus([]), {}, RunRecorder(), StopFlag(), timeout_s=0.2) is None
    assert "no browser came; starting anyway" in capsys.readouterr().out


def test_an_interrupt_while_waiting_ends_the_run():
    stop = StopFlag()
    stop.requested, stop.signal_name = True, "SIGINT"
    code, reason = _wait_for_browser(FakeBus([]), {}, RunRecorder(), stop, timeout_s=30.0)
    assert code == EXIT_INTERRUPTED and "waiting for a browser" in reason


def test_viewer_wait_and_refresh_cap_are_validated():
    cfg = RunConfig()
    cfg.source.video = "v.mp4"
    cfg.viewer.wait_for_browser_s = -1.0
    with pytest.raises(ConfigError, match="--viewer-wait"):
        cfg.validate()
    cfg.viewer.wait_for_browser_s, cfg.viewer.max_update_hz = 5.0, 0.0
    with pytest.raises(ConfigError, match="max_update_hz"):
        cfg.validate()
    cfg.viewer.max_update_hz = 4.0
    cfg.validate()
    assert cfg.to_dict()["viewer"] == {"enabled": True, "host": "127.0.0.1", "port": 8080,
                                       "wait_for_browser_s": 5.0, "max_update_hz": 4.0}
