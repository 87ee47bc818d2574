"""How many optimizer iterations one keyframe update runs (``TuningConfig.schedule``).

* ``fixed``: exactly ``iters_per_keyframe`` iterations per keyframe (the paper's form: Table 4's 32, measured on an
  A100; Algorithm 1 read literally is ``iters_per_keyframe = 1``).
* ``adaptive`` (default): an update runs while the stream has not moved on. It stops after the iteration that
  reaches ``iters_per_keyframe``, or as soon as a newer keyframe exists (the tuner then turns to it: newest first),
  or when one more iteration would overrun ``keyframe_time_share`` x the measured time between keyframes; it runs
  at least ``min_iters_per_keyframe``. On a small CPU this is one or a few iterations per keyframe, so the first
  version is published about one keyframe interval after the second keyframe instead of after 32 iterations.

The time between keyframes is measured on the stream: the mean interval over the last ``WINDOW`` keyframe arrivals.
When the tuner blocks the stream while it tunes (``overlapped=False``: ``--single-process``, where the next frame
waits for the update), its own update time is taken off that clock, so an update's length does not feed back into
the interval it is sized from. The clock is injectable (tests).

The schedule is pure bookkeeping (no torch): :class:`IterationSchedule` is told about keyframes and updates and
answers :meth:`IterationSchedule.continue_update` between iterations.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from tuner.config import TuningConfig

WINDOW = 8
"""Keyframe arrivals the interval estimate averages over."""


@dataclass
class UpdateBudget:
    """What one update may spend: iterations (``min_iters`` .. ``max_iters``) and seconds (None: no time limit)."""

    min_iters: int
    max_iters: int
    seconds: float | None


class IterationSchedule:
    """The iterations-per-keyframe rule of one tuner (see the module docstring).

    Args:
        config: the tuning configuration (``schedule``, ``iters_per_keyframe``, ``min_iters_per_keyframe``,
            ``keyframe_time_share``).
        overlapped: True when the tuner runs beside the tracker (its own process); False when the stream waits for
            each update (single process), so the update time is excluded from the measured keyframe interval.
        clock: monotonic seconds (default ``time.perf_counter``).
    """

    def __init__(self, config: TuningConfig, *, overlapped: bool = True,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.config = config
        self.overlapped = overlapped
        self._clock = clock
        self._busy_s = 0.0
        self._arrivals: deque[float] = deque(maxlen=WINDOW)
        self._iter_s: float | None = None

    def stream_time(self) -> float:
        """The stream's clock: wall seconds, less the tuner's own update time when it blocks the stream."""
        t = self._clock()
        return t if self.overlapped else t - self._busy_s

    def note_keyframe(self) -> None:
        """A new keyframe arrived (call when it is registered)."""
        self._arrivals.append(self.stream_time())

    def note_update(self, seconds: float) -> None:
        """An update took ``seconds`` of wall time."""
        self._busy_s += max(0.0, float(seconds))

    def note_iteration(self, seconds: float) -> None:
        """One iteration took ``seconds`` (running mean: the last iteration weighs 1/2)."""
        s = max(0.0, float(seconds))
        self._iter_s = s if self._iter_s is None else 0.5 * (self._iter_s + s)

    @property
    def keyframe_interval_s(self) -> float | None:
        """Mean seconds between the last ``WINDOW`` keyframes on the stream's clock (None before two)."""
        if len(self._arrivals) < 2:
            return None
        return (self._arrivals[-1] - self._arrivals[0]) / (len(self._arrivals) - 1)

    @property
    def iteration_s(self) -> float | None:
        """Running mean of the seconds per iteration (None before the first)."""
        return self._iter_s

    def budget(self) -> UpdateBudget:
        """The budget of the update about to start."""
        cfg = self.config
        if cfg.schedule == "fixed":
            return UpdateBudget(cfg.iters_per_keyframe, cfg.iters_per_keyframe, None)
        interval = self.keyframe_interval_s
        seconds = None if interval is None else cfg.keyframe_time_share * interval
        return UpdateBudget(min(cfg.min_iters_per_keyframe, cfg.iters_per_keyframe), cfg.iters_per_keyframe, seconds)

    def continue_update(self, budget: UpdateBudget, *, done: int, elapsed_s: float, newer_keyframe: bool) -> bool:
        """Whether to run another iteration after ``done`` of them took ``elapsed_s`` seconds; ``newer_keyframe``:
        a keyframe newer than the one being tuned already exists."""
        if self.config.schedule == "fixed":
            return done < budget.max_iters
        if done < budget.min_iters:
            return True
        if done >= budget.max_iters or newer_keyframe or budget.seconds is None:
            return False
        per_iter = self._iter_s if self._iter_s is not None else elapsed_s / max(done, 1)
        return elapsed_s + per_iter <= budget.seconds
