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

Between updates (``adaptive`` only; ``fixed`` is the paper's form and never waits), two gates decide when the next
update may start (:meth:`IterationSchedule.may_start`): the duty cycle, ``duty_cycle`` = s < 1: after an update
that took d seconds the tuner idles :func:`idle_after` (d) = d·(1-s)/s seconds on the stream's clock, so that its
updates take at most the share s of the time; and ``tune_every`` = n: an update starts only once the newest
keyframe is n keyframes after the one the previous update trained on. Keyframes that arrive while the tuner waits
are not trained on one by one: the next update takes the newest (``backlog newest``). Once the stream has ended
(:meth:`IterationSchedule.note_stream_end`) there is no tracker left to make room for, and neither gate applies
(the remaining updates go to the saved prompt). :meth:`IterationSchedule.busy_share` reports the share of the time
the updates took while the stream ran.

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


def idle_after(seconds: float, duty_cycle: float) -> float:
    """Seconds to idle after an update of ``seconds`` so that updates take at most ``duty_cycle`` of the time:
    ``seconds * (1 - duty_cycle) / duty_cycle`` (0 for ``duty_cycle`` 1, no wait)."""
    if not 0.0 < duty_cycle <= 1.0:
        raise ValueError(f"duty_cycle must lie in (0, 1], got {duty_cycle}")
    return max(0.0, float(seconds)) * (1.0 - duty_cycle) / duty_cycle


class IterationSchedule:
    """The iterations-per-keyframe rule of one tuner (see the module docstring).

    Args:
        config: the tuning configuration (``schedule``, ``iters_per_keyframe``, ``min_iters_per_keyframe``,
            ``keyframe_time_share``, ``duty_cycle``, ``tune_every``).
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
        self._resume_at: float | None = None  # stream time before which no update starts (duty cycle)
        self._ended_at: float | None = None  # wall clock of the end of the stream
        self._first_start: float | None = None  # wall clock of the first update's start
        self._busy_in_stream_s = 0.0  # wall seconds of the updates that ran before the end of the stream

    def stream_time(self) -> float:
        """The stream's clock: wall seconds, less the tuner's own update time when it blocks the stream."""
        t = self._clock()
        return t if self.overlapped else t - self._busy_s

    def note_keyframe(self) -> None:
        """A new keyframe arrived (call when it is registered)."""
        self._arrivals.append(self.stream_time())

    def note_update(self, seconds: float, *, iterations: int = 1) -> None:
        """An update took ``seconds`` of wall time and ran ``iterations`` (call when it ends). One that ran
        iterations counts towards the busy share and, with ``adaptive`` and ``duty_cycle`` < 1, arms the idle time
        before the next update (:func:`idle_after`); one that ran none (e.g. the first keyframe) only moves the
        single-process stream clock."""
        d = max(0.0, float(seconds))
        self._busy_s += d
        if iterations <= 0:
            return
        now = self._clock()
        if self._first_start is None:
            self._first_start = now - d
        if self._ended_at is None:
            self._busy_in_stream_s += d
        if self.config.schedule == "adaptive" and self.config.duty_cycle < 1.0:
            self._resume_at = self.stream_time() + idle_after(d, self.config.duty_cycle)

    def note_stream_end(self) -> None:
        """The stream has ended: from now on updates start at once (no tracker left to make room for)."""
        if self._ended_at is None:
            self._ended_at = self._clock()

    def wait_s(self) -> float:
        """Seconds (stream clock) of idle time left before the next update may start by the duty cycle (0: none)."""
        if self._resume_at is None or self._ended_at is not None:
            return 0.0
        return max(0.0, self._resume_at - self.stream_time())

    def may_start(self, *, keyframes_since: int) -> bool:
        """Whether an update may start now, ``keyframes_since`` keyframes after the one the previous update trained
        on: always with ``fixed``, before the first update and after the end of the stream; with ``adaptive`` once
        the duty cycle's idle time is over and ``keyframes_since >= tune_every``."""
        if self.config.schedule == "fixed" or self._ended_at is not None or self._first_start is None:
            return True
        return self.wait_s() <= 0.0 and keyframes_since >= self.config.tune_every

    def busy_share(self) -> float | None:
        """Share of the wall time the updates took from the first update's start to the end of the stream (to now
        while it runs); None before the first update."""
        if self._first_start is None:
            return None
        end = self._ended_at if self._ended_at is not None else self._clock()
        span = end - self._first_start
        return min(1.0, self._busy_in_stream_s / span) if span > 0 else 1.0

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
