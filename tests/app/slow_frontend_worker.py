"""The real tracker worker (``frontend.worker``: oracle or network predictor, frontend tracker) with :data:`DELAY_S`
added to every frame: a consumer slower than any socket linger, for the lossless end-of-stream test.

Selected with ``runtime.worker_modules: {tracker: tests.app.slow_frontend_worker}``. A module rather than an
environment variable: workers fork from a fork server started once per test session, so a variable set by a later
test never reaches them.
"""

from __future__ import annotations

import time
from typing import Any

from frontend import worker as _real

DELAY_S = 0.3
"""Seconds added to every tracked frame."""


class SlowFrameTracker:
    """A ``frontend.worker.FrameTracker`` that sleeps :data:`DELAY_S` before each frame, then delegates."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def process(self, frame):
        time.sleep(DELAY_S)
        return self.inner.process(frame)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def make_node(spec) -> Any:
    node = _real.make_node(spec)
    node.tracker = SlowFrameTracker(node.tracker)
    return node


def run_worker(spec) -> int:
    node = make_node(spec)
    return _real.run_tracker_loop(spec, node, info=getattr(node, "info", None))
