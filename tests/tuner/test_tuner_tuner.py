"""The tuning component on the toy network: versions, frozen weights, gradients, safety, backlog, modes."""

from __future__ import annotations

import warnings

import pytest
import torch

from model.errors import PromptError
from tests.tuner.tuner_toynet import ToyNet
from tuner.config import TunerError, TuningConfig
from tuner.inline import run_inline
from tuner.net import parameter_digest
from tuner.objective import Sample, consistency_losses
from tuner.swap import PromptBoard, PromptVersion
from tuner.tuner import PromptTuner, TuningWarning


def _cfg(**kw: object) -> TuningConfig:
    base = {"n_tokens": 4, "iters_per_keyframe": 3, "lr": 1e-2}
    base.update(kw)
    return TuningConfig(**base)  # type: ignore[arg-type]


def test_inline_run_publishes_numbered_versions_and_leaves_weights_bitwise_unchanged(
        toy: ToyNet, kitchen_small: list[torch.Tensor]) -> None:
    digest = parameter_digest(toy)
    board = PromptBoard()
    tuner = PromptTuner(toy, config=_cfg(), board=board)
    assert tuner.version == 0 and float(tuner.latest.prompt.abs().sum()) == 0.0  # zero-initialised
    res = run_inline(kitchen_small[:9], tuner=tuner, keyframe_every=2)
    assert len(res.keyframes) == 5 and len(res.stats) == 4
    assert [s.version for s in res.stats] == [1, 2, 3, 4] and board.latest().version == 4
    assert all(s.accepted == 3 and s.discarded == 0 for s in res.stats)
    assert res.stats[0].global_first is None and res.stats[1].global_first is not None  # K^1 has one earlier kf
    # the tracker uses a version only from the frame after the update that produced it
    assert res.frame_versions == [0, 0, 0, 1, 1, 2, 2, 3, 3]
    assert parameter_digest(toy) == digest
    assert all(not p.requires_grad for p in toy.parameters())
    assert tuner.latest.norm > 0


def test_prompt_gradient_matches_finite_differences_float64(kitchen_small: list[torch.Tensor]) -> None:
    net = ToyNet(seed=1).double()
    frames = [f.double() for f in kitchen_small[:4]]
    # the literal Eq. 5 (global_scale_invariant's detached weight makes its gradient that of the held weight)
    tuner = PromptTuner(net, config=_cfg(global_scale_invariant=False), initial=None)
    for i, f in enumerate(frames):
        with torch.no_grad():
            pts = net.pair(f[None], frames[max(i - 1, 0)][None])[0].pts3d[0] + 0.05
        tuner.add_keyframe(kf_id=i, image=f, pts=pts, conf=torch.ones(pts.shape[:2], dtype=torch.float64))
    sample = Sample(cur=tuner.keyframe(3), prev=tuner.keyframe(2), h1=tuner.keyframe(0), h2=tuner.keyframe(1))
    cfg = tuner.config
    p = (torch.randn(net.new_prompt(4).shape, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 0.3)
    p.requires_grad_(True)
    consistency_losses(net, p, sample, config=cfg).total.backward()
    g = p.grad.clone()
    eps = 1e-6
    gen = torch.Generator().manual_seed(5)
    for _ in range(4):
        d = torch.randn(p.shape, dtype=torch.float64, generator=gen)
        with torch.no_grad():
            lp = float(consistency_losses(net, p + eps * d, sample, config=cfg).total)
            lm = float(consistency_losses(net, p - eps * d, sample, config=cfg).total)
        fd = (lp - lm) / (2 * eps)
        assert fd == pytest.approx(float((g * d).sum()), rel=1e-5, abs=1e-9)


def test_non_finite_loss_is_discarded_with_a_warning(toy: ToyNet, kitchen_small: list[torch.Tensor],
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    board = PromptBoard()
    tuner = PromptTuner(toy, config=_cfg(mode="local"), board=board)
    tuner.add_keyframe(kf_id=0, image=kitchen_small[0], pts=torch.zeros(32, 32, 3) + 1.0)
    tuner.add_keyframe(kf_id=1, image=kitchen_small[1])
    real_decode = toy.decode

    def poisoned(f1, f2):  # noqa: ANN001, ANN202
        v1, v2 = real_decode(f1, f2)
        v1.pts3d = v1.pts3d * float("nan")
        return v1, v2

    monkeypatch.setattr(toy, "decode", poisoned)
    with pytest.warns(TuningWarning, match="non-finite loss"):
        stats = tuner.step()
    assert stats is not None and stats.discarded == 3 and stats.accepted == 0 and not stats.published
    assert tuner.version == 0 and board.latest().version == 0
    assert float(tuner.latest.prompt.abs().sum()) == 0.0


def test_non_finite_gradient_and_exploding_norm_are_discarded(toy: ToyNet, kitchen_small: list[torch.Tensor],
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    tuner = PromptTuner(toy, config=_cfg(mode="local", lr=1e3, max_prompt_norm=1.0, iters_per_keyframe=2))
    tuner.add_keyframe(kf_id=0, image=kitchen_small[0], pts=torch.ones(32, 32, 3))
    tuner.add_keyframe(kf_id=1, image=kitchen_small[1])
    with pytest.warns(TuningWarning, match="max_prompt_norm"):
        stats = tuner.step()
    assert stats.discarded == 2 and tuner.version == 0 and float(tuner.latest.prompt.abs().sum()) == 0.0
    # the optimizer state was rolled back too: a sane step afterwards behaves like a first step
    tuner2 = PromptTuner(toy, config=_cfg(mode="local", max_grad_norm=1e-12, iters_per_keyframe=1))
    tuner2.add_keyframe(kf_id=0, image=kitchen_small[0], pts=torch.ones(32, 32, 3))
    tuner2.add_keyframe(kf_id=1, image=kitchen_small[1])
    with pytest.warns(TuningWarning, match="gradient norm"):
        assert tuner2.step().discarded == 1

    tuner3 = PromptTuner(toy, config=_cfg(mode="local", iters_per_keyframe=1))
    tuner3.add_keyframe(kf_id=0, image=kitchen_small[0], pts=torch.ones(32, 32, 3))
    tuner3.add_keyframe(kf_id=1, image=kitchen_small[1])
    orig_backward = torch.Tensor.backward

    def nan_backward(self, *a, **k):  # noqa: ANN001, ANN202
        orig_backward(self * float("nan"), *a, **k)

    monkeypatch.setattr(torch.Tensor, "backward", nan_backward)
    with pytest.warns(TuningWarning, match="non-finite prompt gradient"):
        assert tuner3.step().discarded == 1
    assert tuner3.version == 0


def test_backlog_newest_trains_on_the_newest_and_counts_drops(toy: ToyNet, kitchen_small: list[torch.Tensor]) -> None:
    tuner = PromptTuner(toy, config=_cfg(iters_per_keyframe=1, max_backlog=3))
    for i in range(6):
        tuner.add_keyframe(kf_id=i, image=kitchen_small[i], pts=torch.ones(32, 32, 3))
    assert tuner.backlog == 3 and tuner.dropped_total == 3  # bounded queue
    stats = tuner.step()
    assert stats.kf_id == 5 and stats.dropped == 2 and tuner.backlog == 0 and tuner.dropped_total == 5
    assert tuner.step() is None


def test_backlog_fifo_keeps_order(toy: ToyNet, kitchen_small: list[torch.Tensor]) -> None:
    tuner = PromptTuner(toy, config=_cfg(iters_per_keyframe=1, backlog="fifo", max_backlog=8))
    for i in range(4):
        tuner.add_keyframe(kf_id=i, image=kitchen_small[i], pts=torch.ones(32, 32, 3))
    ids = [tuner.step().kf_id for _ in range(4)]
    assert ids == [0, 1, 2, 3] and tuner.history[0].skipped == "first keyframe"


@pytest.mark.parametrize("mode", ["off", "local", "global", "full"])
def test_modes_use_only_their_terms(mode: str, toy: ToyNet, kitchen_small: list[torch.Tensor]) -> None:
    tuner = PromptTuner(toy, config=_cfg(mode=mode, iters_per_keyframe=1, backlog="fifo"))
    for i in range(3):
        tuner.add_keyframe(kf_id=i, image=kitchen_small[i], pts=torch.ones(32, 32, 3))
    s0, s1, s2 = tuner.step(), tuner.step(), tuner.step()
    if mode == "off":
        assert s0.skipped == s1.skipped == s2.skipped == "mode off" and tuner.version == 0
        return
    assert s0.skipped == "first keyframe"
    assert (s2.local_first is not None) == (mode in ("local", "full"))
    assert (s2.global_first is not None) == (mode in ("global", "full"))
    if mode == "global":
        assert s1.skipped.startswith("no global term")  # K^1 has a single earlier keyframe
    if mode == "full":
        assert s2.total_first == pytest.approx(0.5 * s2.local_first + 0.5 * s2.global_first)


def test_input_errors(toy: ToyNet, kitchen_small: list[torch.Tensor]) -> None:
    tuner = PromptTuner(toy, config=_cfg())
    tuner.add_keyframe(kf_id=3, image=kitchen_small[0])
    with pytest.raises(TunerError, match="ids must increase"):
        tuner.add_keyframe(kf_id=2, image=kitchen_small[1])
    with pytest.raises(TunerError, match="resolution"):
        tuner.add_keyframe(kf_id=4, image=torch.zeros(3, 16, 32))
    with pytest.raises(TunerError, match="unknown"):
        tuner.update_pointmap(kf_id=9, pts=torch.zeros(32, 32, 3))
    with pytest.raises(TunerError, match=r"\[H, W, 3\]"):
        tuner.add_keyframe(kf_id=5, image=kitchen_small[1], pts=torch.zeros(32, 32))
    with pytest.raises(PromptError, match="another model"):
        PromptTuner(toy, config=_cfg(), initial=PromptVersion.snapshot(torch.zeros(2, 5, 16), version=0))


def test_inline_run_is_deterministic(toy: ToyNet, kitchen_small: list[torch.Tensor]) -> None:
    outs = []
    for _ in range(2):
        tuner = PromptTuner(toy, config=_cfg(iters_per_keyframe=2))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            run_inline(kitchen_small[:7], tuner=tuner, keyframe_every=2)
        outs.append(tuner.latest.prompt)
    assert torch.equal(outs[0], outs[1])


def test_paper_configuration_runs(toy: ToyNet, kitchen_small: list[torch.Tensor]) -> None:
    tuner = PromptTuner(toy, config=TuningConfig.paper(n_tokens=4, iters_per_keyframe=2, lr=1e-2))
    res = run_inline(kitchen_small[:7], tuner=tuner, keyframe_every=2)
    assert tuner.version == 3 and all(s.discarded == 0 for s in res.stats)
    # Σ_z reduction: the loss scales with the number of pixels (32 x 32 here)
    mean_cfg = TuningConfig(n_tokens=4, global_scale_invariant=False)
    s = tuner.sample_for(3)
    with torch.no_grad():
        paper = consistency_losses(toy, tuner.latest.prompt, s, config=tuner.config)
        mean = consistency_losses(toy, tuner.latest.prompt, s, config=mean_cfg)
    assert float(paper.global_) == pytest.approx(32 * 32 * float(mean.global_), rel=1e-5)
