"""The test doubles of :mod:`tests.app.app_doubles` with a tracker slowed to 0.12 s per frame, so that injected
faults land mid-run.

A module of its own rather than an environment variable: workers fork from a fork server whose environment was
fixed when the first run of the test session started it, so a variable set by a later test never reaches them.
"""

from __future__ import annotations

from typing import Any

from tests.app import app_doubles as _doubles

DELAY_S = 0.12
"""Seconds added to every tracked frame."""


def make_node(spec) -> Any:
    if spec.role == "tracker":
        return _doubles.TrackerNode(_doubles.GroundTruthTracker(DELAY_S), keyframe_dir=spec.keyframe_dir)
    return _doubles.make_node(spec)


def run_worker(spec) -> int:
    if spec.role == "tracker":
        return _doubles.run_tracker_loop(spec, make_node(spec))
    return _doubles.run_node(spec, make_node(spec))
