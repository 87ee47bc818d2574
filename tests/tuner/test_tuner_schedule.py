"""The iterations-per-keyframe schedule (``tuner.schedule``) and the tuner following it."""

from __future__ import annotations

import pytest

from tests.tuner.tuner_toynet import ToyNet
from tuner.config import TunerError, TuningConfig
from tuner.schedule import IterationSchedule
from tuner.tuner import PromptTuner


class Clock:
    """A hand-moved clock (seconds)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _arrivals(s: IterationSchedule, clock: Clock, gaps: list[float]) -> None:
    s.note_keyframe()
    for g in gaps:
        clock.t += g
        s.note_keyframe()


def test_fixed_runs_exactly_the_configured_iterations_whatever_the_time() -> None:
    clock = Clock()
    s = IterationSchedule(TuningConfig(schedule="fixed", iters_per_keyframe=5), clock=clock)
    _arrivals(s, clock, [0.1, 0.1])
    b = s.budget()
    assert (b.min_iters, b.max_iters, b.seconds) == (5, 5, None)
    runs = [s.continue_update(b, done=k, elapsed_s=100.0 * k, newer_keyframe=True) for k in range(7)]
    assert runs == [True] * 5 + [False] * 2


def test_adaptive_fills_the_measured_keyframe_interval() -> None:
    clock = Clock()
    s = IterationSchedule(TuningConfig(iters_per_keyframe=32, keyframe_time_share=0.5), clock=clock)
    assert s.budget().seconds is None  # nothing measured: the minimum (1 iteration), published at once
    assert s.continue_update(s.budget(), done=0, elapsed_s=0.0, newer_keyframe=False)
    assert not s.continue_update(s.budget(), done=1, elapsed_s=0.3, newer_keyframe=False)
    _arrivals(s, clock, [2.0, 3.0, 1.0])  # mean interval 2 s over the window
    assert s.keyframe_interval_s == pytest.approx(2.0)
    b = s.budget()
    assert b.seconds == pytest.approx(1.0) and (b.min_iters, b.max_iters) == (1, 32)
    s.note_iteration(0.3)
    # 0.3 s per iteration within 1 s: three iterations (the fourth would end at 1.2 s)
    done = 0
    while s.continue_update(b, done=done, elapsed_s=0.3 * done, newer_keyframe=False):
        done += 1
    assert done == 3
    # a newer keyframe ends the update after the minimum; the cap ends it whatever the budget
    assert not s.continue_update(b, done=1, elapsed_s=0.0, newer_keyframe=True)
    assert s.continue_update(b, done=0, elapsed_s=0.0, newer_keyframe=True)
    s.note_iteration(0.0)
    s.note_iteration(0.0)
    assert not s.continue_update(b, done=32, elapsed_s=0.0, newer_keyframe=False)


def test_adaptive_interval_window_and_single_process_clock() -> None:
    clock = Clock()
    s = IterationSchedule(TuningConfig(), clock=clock)
    _arrivals(s, clock, [10.0] + [1.0] * 8)  # the 10 s gap has left the 8-arrival window
    assert s.keyframe_interval_s == pytest.approx(1.0)
    # the stream waits for each update: the update's own time is not part of the interval
    clock2 = Clock()
    blocking = IterationSchedule(TuningConfig(), overlapped=False, clock=clock2)
    blocking.note_keyframe()
    clock2.t += 1.0  # tracking
    blocking.note_keyframe()
    clock2.t += 5.0  # a 5 s update blocks the stream
    blocking.note_update(5.0)
    clock2.t += 1.0
    blocking.note_keyframe()
    assert blocking.keyframe_interval_s == pytest.approx(1.0)


def test_schedule_config_values_are_checked() -> None:
    with pytest.raises(TunerError, match="schedule"):
        TuningConfig(schedule="sometimes")  # type: ignore[arg-type]
    with pytest.raises(TunerError, match="min_iters_per_keyframe"):
        TuningConfig(min_iters_per_keyframe=0)
    with pytest.raises(TunerError, match="keyframe_time_share"):
        TuningConfig(keyframe_time_share=0.0)
    assert TuningConfig.paper().schedule == "fixed" and TuningConfig.paper().iters_per_keyframe == 32
    assert TuningConfig().schedule == "adaptive"


def _images(n: int):
    import torch

    g = torch.Generator().manual_seed(0)
    return [torch.rand(3, 32, 32, generator=g) * 2 - 1 for _ in range(n)]


def test_the_tuner_follows_the_schedule_and_stops_for_a_newer_keyframe() -> None:
    import torch

    clock = Clock()
    cfg = TuningConfig(mode="full", n_tokens=4, iters_per_keyframe=6, lr=1e-2)
    sched = IterationSchedule(cfg, clock=clock)
    tuner = PromptTuner(ToyNet(), config=cfg, schedule=sched)
    imgs = _images(3)
    pts = torch.ones(32, 32, 3)
    for k in range(2):
        tuner.add_keyframe(kf_id=k, image=imgs[k], pts=pts * (1 + k), conf=torch.full((32, 32), 2.0))
        clock.t += 1.0
    tuner.step()  # keyframe 1; the clock stands still, so the whole 1 s budget allows the cap
    assert tuner.history[-1].iters == 6 and tuner.history[-1].budget_s == pytest.approx(1.0)
    tuner.add_keyframe(kf_id=2, image=imgs[2], pts=pts, conf=torch.full((32, 32), 2.0))
    tuner.newer_keyframe = lambda kf_id: True  # the buffer already holds keyframe 3
    tuner.step()
    assert tuner.history[-1].iters == 1 and tuner.history[-1].published  # the minimum, then the newer one
    fixed = PromptTuner(ToyNet(), config=cfg)  # no schedule: exactly iters_per_keyframe
    for k in range(2):
        fixed.add_keyframe(kf_id=k, image=imgs[k], pts=pts, conf=torch.full((32, 32), 2.0))
    fixed.newer_keyframe = lambda kf_id: True
    fixed.step()
    assert fixed.history[-1].iters == 6
