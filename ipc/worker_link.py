"""What every worker process needs to take part in a run: its spec, the readiness handshake and heartbeats.

A worker module (``frontend/worker.py``, ``backend/worker.py``, ``tuner/worker.py``, ``viewer/worker.py``) exposes
``run_worker(spec: WorkerSpec) -> int`` (the exit code). The app starts it in a spawned process. A typical loop::

    link = WorkerLink(spec, subscribe=[KeyframeAdded, Control, Shutdown])
    component = Component(...)                 # build first (may be slow: load the network)
    link.handshake()                           # answers the app's Hello with Ready
    while not link.stopping:
        for msg in link.poll(timeout_s=0.01):  # Shutdown is handled by the link (sets .stopping)
            component.handle(msg)
        component.step()
        link.heartbeat()                       # rate-limited to spec.heartbeat_s
    link.finish(summary={...})                 # Finished + close

Most workers need no loop of their own: write the component as a :class:`Node` (``handle`` a message, ``step`` idle
work, both returning the messages to publish) and call :func:`run_node`. ``online3r-app --single-process`` drives
the very same nodes in one process (``app.single``), routing each published message to the nodes whose
``SUBSCRIBE`` tuple lists its type, in a fixed order, so results are deterministic.

A worker on another machine builds the same ``WorkerSpec`` with ``tcp://`` endpoints (``Endpoints.tcp``; their
``curve`` holds the client keys copied from the app, ``ipc.bus_keys``) and ``keyframe_dir=None`` (it gets keyframe
data from ``KeyframeAdded`` messages instead of shared memory).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

from ipc.memory import MemoryProbe
from ipc.schema import Finished, Heartbeat, Hello, Message, Ready, Shutdown, WorkerError
from ipc.transport import BusClient, Endpoints


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker process gets from the app (picklable)."""

    role: str
    """``ingest``, ``tracker``, ``backend``, ``tuner`` or ``viewer``."""
    run_id: str
    """Run identifier (answers only Hellos of this run)."""
    endpoints: Endpoints
    """Bus and frame-pipe endpoints."""
    keyframe_dir: str | None = None
    """Directory of the shared keyframe buffer (``ipc.keyframe_buffer``); None for a remote worker."""
    config: Any = None
    """The run's config tree, typed (``app.config.RunConfig``: the components' config dataclasses, picklable; never a
    dict). Each worker reads its own sections (``spec.config.backend``, ``spec.config.runtime``, ...)."""
    heartbeat_s: float = 0.5
    """Seconds between heartbeats."""
    handshake_timeout_s: float = 120.0
    """How long to wait for the app's Hello before giving up."""
    log_file: str | None = None
    """Log file the worker appends to (None: stderr only)."""
    log_level: str = "INFO"
    """Logging level name."""
    fake_cuda: bool = False
    """Test-only: install the fake CUDA device (``ipc.fake_cuda``) in the worker before it starts (the app sets it
    when it runs under the fake device itself, so that workers forked from an older fork server get it too)."""
    weights: Any = None
    """The run's one copy of the frozen network weights (``model.shared_weights.SharedWeights``, loaded by the app;
    shared memory / CUDA IPC when pickled to a worker process); None: a worker that runs the network loads its own
    copy (sharing off, a remote worker, a run without a checkpoint)."""


class SigtermGrace:
    """How a worker process takes SIGTERM: as part of a stop of the whole run, or as an order to die.

    ``timeout`` or a service manager sends SIGTERM to the whole process group: the app gets it too and answers by
    publishing ``Shutdown``, so a worker that died at once would turn a clean stop (exit 130, outputs written) into
    a "worker died" failure. So the first SIGTERM only arms a timer of ``grace_s`` seconds: a ``Shutdown`` seen
    before it expires (:meth:`note_shutdown`, called by :class:`WorkerLink`) cancels it and the worker stops the
    normal way; otherwise the process exits with 143 (128 + SIGTERM) when it expires. A SIGTERM after a Shutdown was
    seen, or a second SIGTERM, exits at once: that is the app terminating a worker that did not stop by itself.

    One instance per process (signal handlers are per process): :data:`SIGTERM_GRACE`, installed by the app's
    worker entry point before the worker module runs.
    """

    def __init__(self) -> None:
        self.grace_s = 2.0
        self.shutdown_seen = False
        self._timer: threading.Timer | None = None

    def install(self, *, grace_s: float = 2.0) -> None:
        """Handle SIGTERM in this (main) thread from now on."""
        self.grace_s = float(grace_s)
        signal.signal(signal.SIGTERM, self._on_sigterm)

    def note_shutdown(self) -> None:
        """A Shutdown from the app arrived: a pending SIGTERM timer no longer applies."""
        self.shutdown_seen = True
        if self._timer is not None:
            self._timer.cancel()

    def _on_sigterm(self, signum, frame) -> None:
        if self.shutdown_seen or self._timer is not None:
            os._exit(128 + signum)
        logging.getLogger("online3r.worker").info("SIGTERM: waiting up to %.1f s for the app's Shutdown",
                                                  self.grace_s)
        self._timer = threading.Timer(self.grace_s, self._expire)
        self._timer.daemon = True
        self._timer.start()

    def _expire(self) -> None:
        if not self.shutdown_seen:
            os._exit(128 + signal.SIGTERM)


SIGTERM_GRACE = SigtermGrace()
"""This process's SIGTERM policy (see :class:`SigtermGrace`)."""


KEEP_ALIVE_LIMIT_S = 1800.0
"""Longest :meth:`WorkerLink.keep_alive` beats for: a first-frame set-up longer than 30 minutes is a hang."""


class WorkerLink:
    """A worker's bus connection with the lifecycle protocol (handshake, heartbeats, shutdown, finish)."""

    def __init__(self, spec: WorkerSpec, *, subscribe: Iterable[type[Message]] | None = None) -> None:
        self.spec = spec
        types = None if subscribe is None else list({*subscribe, Hello, Shutdown})
        self.bus = BusClient(spec.endpoints, subscribe=types)
        self.stopping = False
        """True once a Shutdown arrived."""
        self.shutdown_reason = ""
        self._seq = 0
        self._last_beat = 0.0
        self._ready_sent = False
        self._lock = threading.Lock()  # heartbeats may come from keep_alive's helper thread
        self.memory = MemoryProbe()
        """This process's memory, sampled with every heartbeat; its peaks go into the Finished summary."""

    def handshake(self, *, info: dict[str, Any] | None = None) -> bool:
        """Wait for the app's Hello and answer Ready; False if none came within ``spec.handshake_timeout_s``.

        The Ready info is ``info`` plus :func:`process_info` (log level, heartbeat, torch threads)."""
        deadline = time.monotonic() + self.spec.handshake_timeout_s
        while time.monotonic() < deadline:
            msg = self.bus.recv(0.05)
            if isinstance(msg, Hello) and msg.run_id == self.spec.run_id:
                self.bus.publish(Ready(run_id=self.spec.run_id, role=self.spec.role, pid=os.getpid(),
                                       info={**process_info(self.spec), **(info or {})}))
                self._ready_sent = True
                return True
            if isinstance(msg, Shutdown):
                SIGTERM_GRACE.note_shutdown()
                self.stopping, self.shutdown_reason = True, msg.reason
                return False
        return False

    def poll(self, *, timeout_s: float = 0.0) -> list[Message]:
        """Messages waiting (the first waited for up to ``timeout_s``). Hellos are answered, Shutdown sets
        ``stopping`` and is also returned so that the component can react."""
        out: list[Message] = []
        msg = self.bus.recv(timeout_s)
        while msg is not None:
            if isinstance(msg, Hello):
                if self._ready_sent and msg.run_id == self.spec.run_id:
                    self.bus.publish(Ready(run_id=msg.run_id, role=self.spec.role, pid=os.getpid()))
            else:
                if isinstance(msg, Shutdown):
                    SIGTERM_GRACE.note_shutdown()
                    self.stopping, self.shutdown_reason = True, msg.reason
                out.append(msg)
            msg = self.bus.recv(0.0)
        return out

    def heartbeat(self, *, busy: str = "", force: bool = False) -> None:
        """Publish a Heartbeat if ``spec.heartbeat_s`` passed since the last one (or ``force``)."""
        with self._lock:
            now = time.monotonic()
            if force or now - self._last_beat >= self.spec.heartbeat_s:
                self.memory.sample()
                now_mem = self.memory.last
                self.bus.publish(Heartbeat(role=self.spec.role, pid=os.getpid(), seq=self._seq, busy=busy,
                                           private_bytes=int(now_mem.get("private_bytes", 0)),
                                           shared_bytes=int(now_mem.get("shared_bytes", 0))))
                self._seq += 1
                self._last_beat = now

    def publish(self, msg: Message) -> None:
        """Publish on the bus."""
        with self._lock:
            self.bus.publish(msg)

    @contextmanager
    def keep_alive(self, *, busy: str, limit_s: float = KEEP_ALIVE_LIMIT_S) -> Iterator[None]:
        """Heartbeats (``busy``) from a helper thread while the caller blocks in one long call that cannot beat
        itself: the tracker's set-up on its first frame (loading, and compiling the matching kernels, which took
        minutes on a loaded 2-core CPU's first run, past ``runtime.worker_timeout_s``). The beats stop after
        ``limit_s``, so a set-up that hangs is still taken for a hang. Use it only around such calls: a hang inside
        one is noticed ``limit_s`` late."""
        stop = threading.Event()
        t_end = time.monotonic() + limit_s

        def beat() -> None:
            while not stop.wait(self.spec.heartbeat_s) and time.monotonic() < t_end:
                self.heartbeat(busy=busy, force=True)

        helper = threading.Thread(target=beat, name=f"{self.spec.role}-keep-alive", daemon=True)
        helper.start()
        try:
            yield
        finally:
            stop.set()
            helper.join()

    def error(self, message: str, *, fatal: bool = True, bad_input: bool = False) -> None:
        """Report an error (or a warning with ``fatal=False``) to the app.

        Before the handshake a fresh PUB socket's messages would be lost (ZeroMQ's slow joiner), so an error raised
        during start-up first answers the app's Hello (waiting up to 10 s) and is sent after Ready.
        """
        if not self._ready_sent and not self.stopping:
            timeout = self.spec.handshake_timeout_s
            self.spec = _with_timeout(self.spec, min(10.0, timeout))
            self.handshake()
            self.spec = _with_timeout(self.spec, timeout)
        self.bus.publish(WorkerError(role=self.spec.role, message=message, fatal=fatal, bad_input=bad_input))

    def finish(self, *, summary: dict[str, Any] | None = None) -> None:
        """Publish Finished with ``summary`` (plus ``memory``: this process's peaks, ``ipc.memory``) and close the bus
        connection."""
        summary = dict(summary or {})
        memory = self.memory.report()
        if memory:
            summary.setdefault("memory", memory)
        self.bus.publish(Finished(role=self.spec.role, summary=summary))
        self.close()

    def close(self) -> None:
        """Close the bus connection (pending messages are flushed)."""
        self.bus.close()


def sched_policy() -> str:
    """This process's scheduling class: ``normal`` (time sharing, ``SCHED_OTHER``), ``idle`` (``SCHED_IDLE``),
    ``batch``, ``fifo``, ``rr``, ``deadline``; ``unknown`` where the system does not say (not Linux)."""
    if not hasattr(os, "sched_getscheduler"):
        return "unknown"
    names = {getattr(os, k): v for k, v in (("SCHED_OTHER", "normal"), ("SCHED_IDLE", "idle"),
                                            ("SCHED_BATCH", "batch"), ("SCHED_FIFO", "fifo"), ("SCHED_RR", "rr"),
                                            ("SCHED_DEADLINE", "deadline")) if hasattr(os, k)}
    return names.get(os.sched_getscheduler(0), "unknown")


def process_info(spec: WorkerSpec) -> dict[str, Any]:
    """Facts of this process for the app: its log level, heartbeat period, niceness (``os.nice(0)``), scheduling
    class (:func:`sched_policy`) and torch CPU threads (when torch is loaded)."""
    out: dict[str, Any] = {"log_level": spec.log_level, "heartbeat_s": spec.heartbeat_s, "nice": os.nice(0),
                           "sched_policy": sched_policy()}
    torch = sys.modules.get("torch")
    if torch is not None:
        out["threads"] = int(torch.get_num_threads())
    return out


def _with_timeout(spec: WorkerSpec, timeout: float) -> WorkerSpec:
    return dataclasses.replace(spec, handshake_timeout_s=timeout)


@runtime_checkable
class Node(Protocol):
    """A process's component seen by the runtime: message in, messages out. No sockets, no threads."""

    ROLE: ClassVar[str]
    """Worker role (``tracker``, ``backend``, ``tuner``, ``viewer``)."""
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]]
    """Message types delivered to :meth:`handle` (Shutdown is always delivered)."""

    def handle(self, msg: Message) -> list[Message]:
        """React to one message; return the messages to publish (in order)."""
        ...

    def step(self) -> list[Message]:
        """Do one bounded unit of pending work (e.g. one solve, one tuning step); ``[]`` when there is none."""
        ...

    def summary(self) -> dict[str, Any]:
        """Plain-data summary for ``summary.json`` (counts, per-stage seconds)."""
        ...

    def close(self) -> None:
        """Release resources (called once, also after errors)."""
        ...


def run_node(spec: WorkerSpec, node: Node, *, info: dict[str, Any] | None = None,
             idle_sleep_s: float = 0.005) -> int:
    """The standard worker loop around ``node``; returns the process exit code (0 ok, 1 error).

    Handshake, then until Shutdown: deliver bus messages to ``node.handle``, run ``node.step`` when no message is
    waiting, publish what both return, heartbeat. On ``Shutdown(drain=True)`` the node's ``step`` runs until it
    returns ``[]`` (or a ``Shutdown(drain=False)`` arrives: the app's deadline) before Finished is sent. An
    exception is reported as a WorkerError and gives exit code 1.
    """
    log = logging.getLogger(f"online3r.{spec.role}")
    link = WorkerLink(spec, subscribe=node.SUBSCRIBE)
    code = 0
    try:
        if not link.handshake(info=info):
            if not link.stopping:
                log.error("%s: no Hello from the app within %.0f s", spec.role, spec.handshake_timeout_s)
                return 1
            return 0
        while not link.stopping:
            msgs = link.poll(timeout_s=0.0)
            for msg in msgs:
                if isinstance(msg, Shutdown):
                    if msg.drain:
                        _drain(link, node, log)
                    break
                _publish_all(link, node.handle(msg))
            if link.stopping:
                break
            worked = bool(msgs) or _publish_all(link, node.step())
            if not worked:
                time.sleep(idle_sleep_s)
            link.heartbeat(busy="working" if worked else "idle (waiting for messages)")
    except Exception as exc:  # reported to the app, which decides what the run does
        log.exception("%s failed", spec.role)
        code = 1
        try:
            link.error(f"{spec.role} failed: {type(exc).__name__}: {exc}", fatal=True)
        except Exception:
            log.debug("could not report the error", exc_info=True)
    finally:
        try:
            summary = node.summary()
        except Exception as exc:
            summary = {"summary_error": str(exc)}
        try:
            node.close()
        finally:
            link.finish(summary=summary)
    return code


def _drain(link: WorkerLink, node: Node, log: logging.Logger) -> None:
    """Run ``node.step`` until it returns ``[]`` (the pending work is done), handing the node the messages that
    still arrive; stop early when the app sends ``Shutdown(drain=False)`` (its stop deadline is near)."""
    while _publish_all(link, node.step()):
        link.heartbeat(busy="draining")
        for msg in link.poll(timeout_s=0.0):
            if isinstance(msg, Shutdown):
                if not msg.drain:
                    log.warning("%s: stopped draining at the app's request (%s); pending work dropped",
                                link.spec.role, msg.reason)
                    return
                continue
            _publish_all(link, node.handle(msg))


def _publish_all(link: WorkerLink, msgs: list[Message]) -> bool:
    for m in msgs:
        link.publish(m)
    return bool(msgs)
