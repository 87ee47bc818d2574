"""The app's hold of the run start until a browser opens the viewer (``viewer.wait_for_browser_s``)."""

from __future__ import annotations

import pytest

from app.config import ConfigError, config_from_dict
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
    src = {"video": "v.mp4"}
    with pytest.raises(ConfigError, match="viewer.wait_for_browser_s: "):
        config_from_dict({"source": src, "viewer": {"wait_for_browser_s": -1.0}})
    with pytest.raises(ConfigError, match="viewer.max_update_hz: "):
        config_from_dict({"source": src, "viewer": {"wait_for_browser_s": 5.0, "max_update_hz": 0.0}})
    cfg = config_from_dict({"source": src, "viewer": {"wait_for_browser_s": 5.0, "max_update_hz": 4.0}}).validate()
    v = cfg.to_dict()["viewer"]
    assert (v["enabled"], v["host"], v["port"], v["wait_for_browser_s"], v["max_update_hz"]) == (
        True, "127.0.0.1", 8080, 5.0, 4.0)
