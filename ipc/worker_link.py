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

A worker on another machine builds the same ``WorkerSpec`` with ``tcp://`` endpoints (``Endpoints.tcp``) and
``keyframe_dir=None`` (it gets keyframe data from ``KeyframeAdded`` messages instead of shared memory).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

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
    config: dict = field(default_factory=dict)
    """The run config as plain data (``app.config.RunConfig`` via ``dataclasses.asdict``)."""
    heartbeat_s: float = 0.5
    """Seconds between heartbeats."""
    handshake_timeout_s: float = 120.0
    """How long to wait for the app's Hello before giving up."""
    log_file: str | None = None
    """Log file the worker appends to (None: stderr only)."""
    log_level: str = "INFO"
    """Logging level name."""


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

    def handshake(self, *, info: dict[str, Any] | None = None) -> bool:
        """Wait for the app's Hello and answer Ready; False if none came within ``spec.handshake_timeout_s``."""
        deadline = time.monotonic() + self.spec.handshake_timeout_s
        while time.monotonic() < deadline:
            msg = self.bus.recv(0.05)
            if isinstance(msg, Hello) and msg.run_id == self.spec.run_id:
                self.bus.publish(Ready(run_id=self.spec.run_id, role=self.spec.role, pid=os.getpid(),
                                       info=dict(info or {})))
                self._ready_sent = True
                return True
            if isinstance(msg, Shutdown):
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
                    self.stopping, self.shutdown_reason = True, msg.reason
                out.append(msg)
            msg = self.bus.recv(0.0)
        return out

    def heartbeat(self, *, busy: str = "", force: bool = False) -> None:
        """Publish a Heartbeat if ``spec.heartbeat_s`` passed since the last one (or ``force``)."""
        now = time.monotonic()
        if force or now - self._last_beat >= self.spec.heartbeat_s:
            self.bus.publish(Heartbeat(role=self.spec.role, pid=os.getpid(), seq=self._seq, busy=busy))
            self._seq += 1
            self._last_beat = now

    def publish(self, msg: Message) -> None:
        """Publish on the bus."""
        self.bus.publish(msg)

    def error(self, message: str, *, fatal: bool = True, bad_input: bool = False) -> None:
        """Report an error (or a warning with ``fatal=False``) to the app."""
        self.bus.publish(WorkerError(role=self.spec.role, message=message, fatal=fatal, bad_input=bad_input))

    def finish(self, *, summary: dict[str, Any] | None = None) -> None:
        """Publish Finished with ``summary`` and close the bus connection."""
        self.bus.publish(Finished(role=self.spec.role, summary=dict(summary or {})))
        self.close()

    def close(self) -> None:
        """Close the bus connection (pending messages are flushed)."""
        self.bus.close()
