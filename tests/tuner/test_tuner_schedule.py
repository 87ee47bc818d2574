"""The iterations-per-keyframe schedule (``tuner.schedule``) and the tuner following it."""

from __future__ import annotations

import pytest

from tests.tuner.tuner_toynet import ToyNet
from tuner.config import TunerError, TuningConfig
from tuner.schedule import IterationSchedule, idle_after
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


def test_idle_after_is_the_duty_cycle_arithmetic() -> None:
    assert idle_after(1.0, 0.3) == pytest.approx(0.7 / 0.3)  # 1 s busy, then 2.33 s idle: 30 % of the time busy
    assert idle_after(2.0, 0.5) == pytest.approx(2.0)
    assert idle_after(3.0, 1.0) == 0.0  # no duty cycle
    assert idle_after(-1.0, 0.5) == 0.0
    with pytest.raises(ValueError, match="duty_cycle"):
        idle_after(1.0, 0.0)
    with pytest.raises(TunerError, match="duty_cycle"):
        TuningConfig(duty_cycle=1.5)
    with pytest.raises(TunerError, match="tune_every"):
        TuningConfig(tune_every=0)


def test_duty_cycle_and_tune_every_hold_the_next_update_back() -> None:
    clock = Clock()
    s = IterationSchedule(TuningConfig(duty_cycle=0.25, tune_every=2), clock=clock)
    assert s.may_start(keyframes_since=0) and s.busy_share() is None  # the first update waits for nothing
    s.note_update(0.01, iterations=0)  # an update that ran nothing (the first keyframe) arms no wait
    assert s.may_start(keyframes_since=0)
    clock.t += 2.0  # an update of 2 s ends
    s.note_update(2.0)
    assert s.wait_s() == pytest.approx(6.0)  # 2 s busy at a 25 % duty cycle: 6 s idle
    clock.t += 5.9
    assert not s.may_start(keyframes_since=5)
    clock.t += 0.2
    assert s.may_start(keyframes_since=2) and not s.may_start(keyframes_since=1)  # tune_every 2
    assert s.busy_share() == pytest.approx(2.0 / 8.1)
    clock.t += 1.0
    s.note_update(1.0)  # a second update right away: 3 s busy in 9.1 s
    assert not s.may_start(keyframes_since=2)
    s.note_stream_end()  # nothing left to make room for: no wait, and the share stops counting
    assert s.may_start(keyframes_since=0) and s.wait_s() == 0.0
    clock.t += 10.0
    s.note_update(10.0)
    assert s.busy_share() == pytest.approx(3.0 / 9.1)
    # the paper's form never waits; neither does a duty cycle of 1
    for cfg in (TuningConfig(schedule="fixed", duty_cycle=0.1, tune_every=3), TuningConfig(duty_cycle=1.0)):
        f = IterationSchedule(cfg, clock=clock)
        f.note_update(5.0)
        assert f.may_start(keyframes_since=3 if cfg.schedule == "fixed" else 1) and f.wait_s() == 0.0


def test_single_process_duty_cycle_waits_on_the_stream_clock() -> None:
    clock = Clock()
    s = IterationSchedule(TuningConfig(duty_cycle=0.5), overlapped=False, clock=clock)
    clock.t += 3.0  # the stream waits for a 3 s update
    s.note_update(3.0)
    assert s.wait_s() == pytest.approx(3.0)  # tracking (not the update) must fill the next 3 s
    clock.t += 2.0
    assert not s.may_start(keyframes_since=1)
    clock.t += 1.0
    assert s.may_start(keyframes_since=1)


def test_the_tuner_node_idles_between_updates_until_the_end_of_the_stream() -> None:
    import numpy as np

    from ipc.schema import EndOfStream, KeyframeAdded, PromptVersion
    from tuner.worker import TunerNode

    clock = Clock()
    cfg = TuningConfig(mode="full", n_tokens=4, iters_per_keyframe=1, lr=1e-2, duty_cycle=0.01)
    node = TunerNode(PromptTuner(ToyNet(), config=cfg, schedule=IterationSchedule(cfg, clock=clock)))
    rng = np.random.default_rng(0)

    def kf(k: int) -> KeyframeAdded:
        return KeyframeAdded(kf_id=k, frame_index=k, timestamp=float(k), T_world_cam=np.eye(1, 8)[0],
                             rgb=rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                             pointmap=np.ones((32, 32, 3), np.float32), conf=np.full((32, 32), 2.0, np.float32))

    def published() -> bool:
        return any(isinstance(m, PromptVersion) for m in node.step())

    node.handle(kf(0))
    node.step()  # keyframe 0: nothing to train
    node.handle(kf(1))
    assert published()  # the first update starts at once
    d = node.tuner.history[-1].step_time_s
    node.handle(kf(2))
    node.handle(kf(3))
    assert node.step() == [] and node.tuner.backlog == 2  # idling (99 x the update's time): the keyframes wait
    clock.t += 99.5 * d
    assert published() and node.tuner.history[-1].kf_id == 3 and node.tuner.history[-1].dropped == 1  # the newest
    node.handle(kf(4))
    assert node.step() == []
    node.handle(EndOfStream(n_frames=5))
    assert published()  # after the end no idling: the pending keyframe is trained at once
    s = node.summary()
    assert s["duty_cycle"] == 0.01 and s["sched_policy"] == "normal"
    assert 0.0 < s["busy_share"] <= 1.0
