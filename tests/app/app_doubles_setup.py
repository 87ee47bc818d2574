"""The test doubles of :mod:`tests.app.app_doubles` with a tracker whose first frame takes ``SETUP_S`` seconds (a
set-up that loads a network and compiles kernels), longer than the run's ``runtime.worker_timeout_s`` in
``tests/app/test_slow_setup.py``.

A module of its own rather than an environment variable: workers fork from a fork server whose environment was
fixed when the first run of the test session started it.
"""

from __future__ import annotations

import time
from typing import Any

from tests.app import app_doubles as _doubles

SETUP_S = 4.0
"""Seconds the first tracked frame blocks (no heartbeat can come from the tracker's loop meanwhile)."""


class SlowSetupTracker(_doubles.GroundTruthTracker):
    """:class:`tests.app.app_doubles.GroundTruthTracker` whose first frame blocks for ``SETUP_S``."""

    def process(self, frame) -> Any:
        if self.n == 0:
            time.sleep(SETUP_S)
        return super().process(frame)


def run_worker(spec) -> int:
    if spec.role == "tracker":
        return _doubles.run_tracker_loop(spec, _doubles.TrackerNode(SlowSetupTracker(), keyframe_dir=spec.keyframe_dir))
    return _doubles.run_node(spec, _doubles.make_node(spec))
