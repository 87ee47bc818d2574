"""A tracker double that stops consuming: it tracks :data:`STOP_AFTER` frames, then never reads the frame pipe
again while it keeps heartbeating ``waiting for frames`` and answering Shutdown (a worker that waits forever,
alive). Ingestion then blocks on the full queue: the app's stall check must end the run (exit 1, outputs written).

:func:`run_swallowing_end` is the other stall: every frame is tracked but the EndOfStream is never forwarded, so
ingestion waits for the end acknowledgement forever (module ``tests.app.stall_doubles_end``); :func:`run_losing_one`
loses frame :data:`LOST_INDEX` on the way (read from the pipe, never tracked nor counted): a replay whose counts
differ (module ``tests.app.stall_doubles_lose``). Other roles are the doubles of :mod:`tests.app.app_doubles`.
"""

from __future__ import annotations

import logging

from ipc.schema import BUSY_TRACKING, BUSY_WAITING_FOR_FRAMES, EndOfStream, Shutdown
from tests.app import app_doubles as _doubles

STOP_AFTER = 10
"""Frames tracked before the double stops reading the pipe."""
LOST_INDEX = 5
"""The frame :func:`run_losing_one` loses."""

log = logging.getLogger("online3r.tracker")


def _loop(spec, *, stop_after: int | None, forward_end: bool, lose: int | None = None) -> int:
    from ipc.transport import FrameReceiver
    from ipc.worker_link import WorkerLink

    node = _doubles.make_node(spec)
    link = WorkerLink(spec, subscribe=[*node.SUBSCRIBE, Shutdown])
    rx = FrameReceiver(spec.endpoints.frames, queue_size=spec.config.runtime.queue_size)
    try:
        if not link.handshake():
            return 0
        reading = True
        while not link.stopping:
            link.poll(timeout_s=0.0 if reading else 0.05)
            if reading and stop_after is not None and node.n_received >= stop_after:
                reading = False
                log.info("stall double: stopped reading frames after %d", node.n_received)
            frame = rx.recv(timeout_s=0.01) if reading else None
            if lose is not None and getattr(frame, "index", None) == lose:
                log.info("stall double: lost frame %d", lose)
                frame = None
            if frame is not None:
                outs = node.handle_frame(frame)
                if isinstance(frame, EndOfStream):
                    reading = False
                    log.info("stall double: swallowed the end of stream after %d frames", node.n_received)
                    outs = [m for m in outs if not isinstance(m, EndOfStream)] if not forward_end else outs
                for out in outs:
                    link.publish(out)
            busy = BUSY_TRACKING if reading else BUSY_WAITING_FOR_FRAMES
            link.heartbeat(busy=f"{busy} (received {node.n_received} frames)")
    finally:
        rx.close()
        summary = node.summary()
        node.close()
        link.finish(summary=summary)
    return 0


def run_worker(spec) -> int:
    if spec.role == "tracker":
        return _loop(spec, stop_after=STOP_AFTER, forward_end=True)
    return _doubles.run_worker(spec)


def run_swallowing_end(spec) -> int:
    """Tracker: every frame, but the EndOfStream is kept (never acknowledged)."""
    if spec.role == "tracker":
        return _loop(spec, stop_after=None, forward_end=False)
    return _doubles.run_worker(spec)


def run_losing_one(spec) -> int:
    """Tracker: every frame but :data:`LOST_INDEX`, which is read and dropped; the end is forwarded."""
    if spec.role == "tracker":
        return _loop(spec, stop_after=None, forward_end=True, lose=LOST_INDEX)
    return _doubles.run_worker(spec)


make_node = _doubles.make_node
