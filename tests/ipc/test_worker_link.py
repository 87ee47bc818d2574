"""Worker link: handshake, heartbeats, run_node loop with drain-on-shutdown, error reporting, in a real process."""

from __future__ import annotations

import multiprocessing as mp
import time
from typing import Any, ClassVar

from ipc.schema import Finished, Heartbeat, Hello, Message, Ready, Shutdown, TuningStats, WorkerError
from ipc.transport import Broker, BusClient, Endpoints, make_runtime_dir
from ipc.worker_link import Node, WorkerSpec, run_node


class CountingNode:
    """Echoes TuningStats with step + 100."""

    ROLE: ClassVar[str] = "tuner"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (TuningStats,)

    def __init__(self, fail_on: int = -1) -> None:
        self.seen = 0
        self.fail_on = fail_on

    def handle(self, msg: Message) -> list[Message]:
        assert isinstance(msg, TuningStats)
        if msg.step == self.fail_on:
            raise RuntimeError("boom")
        if msg.step >= 100:  # our own echo: the bus delivers a node's messages to itself too
            return []
        self.seen += 1
        return [TuningStats(version=0, step=msg.step + 100)]

    def step(self) -> list[Message]:
        return []

    def summary(self) -> dict[str, Any]:
        return {"seen": self.seen}

    def close(self) -> None:
        pass


class EndlessNode(CountingNode):
    """Always has more work: each step publishes one TuningStats (a backend far behind the tracker)."""

    def step(self) -> list[Message]:
        time.sleep(0.02)
        self.seen += 1
        return [TuningStats(version=0, step=1000 + self.seen)]


def _entry(spec: WorkerSpec, fail_on: int, endless: bool = False) -> None:
    raise SystemExit(run_node(spec, EndlessNode(fail_on) if endless else CountingNode(fail_on)))


def _start(tmp_path, fail_on=-1, endless=False):
    eps = Endpoints.ipc(make_runtime_dir(tmp_path))
    broker = Broker(eps)
    app = BusClient(eps)
    spec = WorkerSpec(role="tuner", run_id="r1", endpoints=eps, heartbeat_s=0.05, handshake_timeout_s=20)
    proc = mp.get_context("spawn").Process(target=_entry, args=(spec, fail_on, endless))
    proc.start()
    deadline = time.monotonic() + 30
    ready = None
    while ready is None and time.monotonic() < deadline:
        app.publish(Hello(run_id="r1"))
        m = app.recv(0.1)
        if isinstance(m, Ready):
            ready = m
    assert ready is not None and ready.role == "tuner" and ready.pid == proc.pid
    return broker, app, proc


def _collect(app, until, timeout=20.0):
    got = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = app.recv(0.1)
        if m is not None:
            got.append(m)
            if until(m):
                break
    return got


def _close(broker, app, proc):
    if proc.is_alive():
        proc.kill()
    app.close()
    broker.close()


def test_protocol_is_satisfied():
    assert isinstance(CountingNode(), Node)


def test_run_node_handshake_echo_heartbeat_and_finish(tmp_path):
    broker, app, proc = _start(tmp_path)
    try:
        app.publish(TuningStats(version=0, step=1))
        got = _collect(app, lambda m: isinstance(m, TuningStats) and m.step == 101)
        assert any(isinstance(m, TuningStats) and m.step == 101 for m in got)
        got = _collect(app, lambda m: isinstance(m, Heartbeat))
        assert any(isinstance(m, Heartbeat) and m.role == "tuner" for m in got)
        app.publish(Shutdown(reason="done", drain=True))
        got = _collect(app, lambda m: isinstance(m, Finished))
        fin = [m for m in got if isinstance(m, Finished)]
        assert fin and {k: v for k, v in fin[0].summary.items() if k != "memory"} == {"seen": 1}
        mem = fin[0].summary["memory"]  # the link adds this process's memory peaks (ipc.memory)
        assert mem["peak_private_bytes"] > 0 and mem["peak_rss_bytes"] >= mem["peak_private_bytes"]
        proc.join(20)
        assert proc.exitcode == 0
    finally:
        _close(broker, app, proc)


def test_run_node_reports_errors_and_exits_1(tmp_path):
    broker, app, proc = _start(tmp_path, fail_on=5)
    try:
        app.publish(TuningStats(version=0, step=5))
        got = _collect(app, lambda m: isinstance(m, Finished))
        errs = [m for m in got if isinstance(m, WorkerError)]
        assert errs and "boom" in errs[0].message and errs[0].fatal
        proc.join(20)
        assert proc.exitcode == 1
    finally:
        _close(broker, app, proc)


def test_a_drain_that_does_not_end_stops_at_the_apps_request(tmp_path):
    """Shutdown(drain=True) runs the pending work; a later Shutdown(drain=False) (the app's stop deadline is near)
    ends the drain after the current step: the worker still sends its summary and exits 0."""
    broker, app, proc = _start(tmp_path, endless=True)
    try:
        app.publish(Shutdown(reason="done", drain=True))
        got = _collect(app, lambda m: isinstance(m, Heartbeat) and m.busy == "draining")
        assert any(isinstance(m, Heartbeat) and m.busy == "draining" for m in got)
        time.sleep(0.3)
        assert proc.is_alive()  # still draining: the node always has more work
        app.publish(Shutdown(reason="done", drain=False))
        got = _collect(app, lambda m: isinstance(m, Finished))
        fin = [m for m in got if isinstance(m, Finished)]
        assert fin and fin[0].summary["seen"] > 5
        proc.join(20)
        assert proc.exitcode == 0
    finally:
        _close(broker, app, proc)


def test_a_message_sent_during_a_drain_reaches_handle(tmp_path):
    """While a node drains its queue (``Shutdown(drain=True)``), the messages that still arrive are handed to its
    ``handle``: the echo of one sent mid-drain comes back before the drain is cut. The worker, alive for more than
    ``MemoryProbe``'s 5 s, has handed free heap memory back at least once, and reports peaks of a small process."""
    broker, app, proc = _start(tmp_path, endless=True)
    t0 = time.monotonic()  # the worker's memory probe started before it answered the handshake
    try:
        app.publish(Shutdown(reason="done", drain=True))
        got = _collect(app, lambda m: isinstance(m, Heartbeat) and m.busy == "draining")
        assert any(isinstance(m, Heartbeat) and m.busy == "draining" for m in got)
        app.publish(TuningStats(version=0, step=7))
        got = _collect(app, lambda m: isinstance(m, TuningStats) and m.step == 107, timeout=10.0)
        assert any(isinstance(m, TuningStats) and m.step == 107 for m in got), "the mid-drain message was lost"
        assert not any(isinstance(m, Finished) for m in got) and proc.is_alive()  # still draining when it came
        time.sleep(max(0.0, t0 + 5.6 - time.monotonic()))  # past the first due release of free heap memory
        app.publish(Shutdown(reason="done", drain=False))
        fin = [m for m in _collect(app, lambda m: isinstance(m, Finished)) if isinstance(m, Finished)]
        assert fin
        mem = fin[0].summary["memory"]
        assert mem["trims"] >= 1 and mem["trim_seconds"] < 1.0, mem
        mib = 1 << 20
        # a Python process with numpy and ZeroMQ, no model: tens of MiB private, not hundreds
        assert 5 * mib < mem["peak_private_bytes"] < 400 * mib, mem
        assert mem["peak_private_bytes"] <= mem["peak_rss_bytes"] < 1024 * mib, mem
        proc.join(20)
        assert proc.exitcode == 0
    finally:
        _close(broker, app, proc)
