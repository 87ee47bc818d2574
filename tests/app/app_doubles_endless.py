"""The test doubles of :mod:`tests.app.app_doubles` with a backend that never finishes draining (a backend far
behind the tracker at the end of a run): every ``step`` is 0.2 s of work and there is always more.

A module of its own (``runtime.worker_modules``) for the reason :mod:`tests.app.app_doubles_slow` gives.
"""

from __future__ import annotations

import time
from typing import Any

from tests.app import app_doubles as _doubles


class EndlessBackend(_doubles.EchoBackend):
    """Always has another keyframe to join: ``step`` never returns ``[]``."""

    def step(self) -> list:
        time.sleep(0.2)
        self.pending = max(self.pending, 1) if self.poses else 0
        return super().step()

    def summary(self) -> dict:
        return {"solves": self.version, "endless": True}


def make_node(spec) -> Any:
    if spec.role == "backend":
        return EndlessBackend()
    return _doubles.make_node(spec)


def run_worker(spec) -> int:
    node = make_node(spec)
    if spec.role == "tracker":
        return _doubles.run_tracker_loop(spec, node)
    return _doubles.run_node(spec, node)
