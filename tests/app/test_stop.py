"""The app's end of a run (``app.runtime._stop``) against a scripted bus: when the stop request goes out."""

from __future__ import annotations

import time

import app.runtime as rt
from app.runtime import Worker
from ipc.schema import Finished, Shutdown


class ScriptedBus:
    """Records every published message with its monotonic time; a draining worker answers ``Shutdown(drain=False)``
    with its Finished (as ``ipc.worker_link.run_node`` does), and nothing else arrives."""

    def __init__(self) -> None:
        self.sent: list[tuple[float, Shutdown]] = []
        self.inbox: list = []

    def publish(self, msg) -> None:
        self.sent.append((time.monotonic(), msg))
        if isinstance(msg, Shutdown) and not msg.drain and not self.inbox:
            self.inbox.append(Finished(role="backend", summary={"solves": 1}))

    def recv(self, timeout_s: float):
        if self.inbox:
            return self.inbox.pop(0)
        time.sleep(timeout_s)
        return None

    def drain(self) -> list:
        out, self.inbox = self.inbox, []
        return out


class Recorder:
    def __init__(self) -> None:
        self.got: list = []

    def handle(self, msg) -> None:
        self.got.append(msg)


def test_the_stop_request_goes_out_at_the_deadline_minus_the_cut_not_before(monkeypatch):
    """A backend still draining: ``Shutdown(drain=True)`` at once and repeated, ``Shutdown(drain=False)`` no earlier
    than the stop deadline minus ``DRAIN_CUT_S`` (the backend has that long to finish its queue), then its summary
    ends the wait before the deadline."""
    monkeypatch.setattr(rt, "DRAIN_CUT_S", 0.8)
    timeout = 2.0  # the cut is min(DRAIN_CUT_S, timeout / 2) = 0.8 s before the deadline
    bus, rec = ScriptedBus(), Recorder()
    workers = {"backend": Worker(role="backend", process=None, ready=True)}
    t0 = time.monotonic()
    rt._stop(bus, workers, rec, drain=True, reason="end of input", timeout_s=timeout)  # type: ignore[arg-type]
    t_end = time.monotonic()
    stops = [(t - t0, m) for t, m in bus.sent]
    assert stops[0][1].drain and stops[0][0] < 0.1  # the drain request at once
    first_cut = next(t for t, m in stops if not m.drain)
    assert first_cut >= timeout - 0.8 - 1e-3  # the backend had until the cut to drain
    assert first_cut < timeout - 0.8 + 0.3  # ... and was asked to stop soon after it
    assert all(m.drain for t, m in stops if t < first_cut)
    assert workers["backend"].finished and [type(m) for m in rec.got] == [Finished]
    assert t_end - t0 < timeout  # its summary ended the wait


def test_a_short_stop_timeout_cuts_at_its_half(monkeypatch):
    timeout = 1.0
    monkeypatch.setattr(rt, "DRAIN_CUT_S", 10.0)
    bus = ScriptedBus()
    workers = {"backend": Worker(role="backend", process=None, ready=True)}
    t0 = time.monotonic()
    rt._stop(bus, workers, Recorder(), drain=True, reason="end of input", timeout_s=timeout)  # type: ignore[arg-type]
    first_cut = next(t - t0 for t, m in bus.sent if not m.drain)
    assert timeout / 2 - 1e-3 <= first_cut < timeout / 2 + 0.3
