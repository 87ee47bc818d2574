"""The feature hold and the scale hold of the tuning objective (``tuning.hold_weight``, ``scale_hold_weight``).

They keep what the tracker matches and weighs with (descriptors, confidences) and the output's scale near the
starting prompt's; the paper's objective has neither (``TuningConfig.paper()``).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import model
from tests.tuner.tuner_frames import load_frames
from tuner.config import TunerError, TuningConfig
from tuner.losses import feature_hold_loss, scale_hold_loss
from tuner.objective import Sample, consistency_losses, hold_reference
from tuner.tuner import PromptTuner

W, H = 64, 48


@pytest.fixture(scope="module")
def setup(shared_dir: Path) -> tuple[model.MASt3R, Sample]:
    torch.manual_seed(0)
    net = model.MASt3R(model.get_preset("test-small")).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    frames = load_frames(shared_dir, kind="7scenes", start=0, count=4, stride=8, width=W, height=H)
    tuner = PromptTuner(net, config=TuningConfig(n_tokens=4))
    for i, f in enumerate(frames):
        with torch.no_grad():
            v1, _ = net.pair(f[None], frames[max(i - 1, 0)][None])
        tuner.add_keyframe(kf_id=i, image=f, pts=v1.pts3d[0].clone() * 1.1, conf=v1.conf[0].clone())
    return net, Sample(cur=tuner.keyframe(3), prev=tuner.keyframe(2), h1=tuner.keyframe(0), h2=tuner.keyframe(1))


def _hold_grad(net: model.MASt3R, sample: Sample, prompt: torch.Tensor, cfg: TuningConfig,
               ref: dict[str, torch.Tensor], term: str) -> tuple[torch.Tensor, object]:
    p = prompt.clone().requires_grad_(True)
    terms = consistency_losses(net, p, sample, config=cfg, reference=ref)
    value = getattr(terms, term)
    assert value is not None, f"the {term} term was not formed"
    (g,) = torch.autograd.grad(value, p, retain_graph=True)
    return g, terms


@pytest.mark.parametrize(("term", "field"), [("hold", "hold_weight"), ("scale", "scale_hold_weight")])
def test_hold_gradient_is_zero_at_the_start_and_pulls_back_after_the_prompt_moved(
        setup: tuple[model.MASt3R, Sample], term: str, field: str) -> None:
    net, sample = setup
    cfg = TuningConfig(n_tokens=4, mode="full", **{field: 2.0})
    start = net.new_prompt(4)
    assert sample.prev is not None
    ref = hold_reference(net, start, sample.prev, sample.cur)
    g0, terms0 = _hold_grad(net, sample, start, cfg, ref, term)
    moved = start + 0.3 * torch.randn(start.shape, generator=torch.Generator().manual_seed(3))
    g1, terms1 = _hold_grad(net, sample, moved, cfg, ref, term)
    v0, v1 = float(getattr(terms0, term).detach()), float(getattr(terms1, term).detach())
    assert v1 > 0.0 and v0 < 1e-4 * v1
    assert float(g1.norm()) > 0.0 and float(g0.norm()) < 1e-3 * float(g1.norm())
    # the weighted term is in the total the optimizer minimises
    expected = 0.5 * terms1.local + 0.5 * terms1.global_ + 2.0 * getattr(terms1, term)
    assert torch.allclose(terms1.total, expected, rtol=1e-5, atol=1e-7)
    # a step against the hold's gradient lowers it: it pulls the outputs back towards the starting prompt's
    back = moved - 0.5 * v1 / float(g1.norm()) ** 2 * g1
    _, terms2 = _hold_grad(net, sample, back, cfg, ref, term)
    assert float(getattr(terms2, term).detach()) < v1


def test_feature_hold_covers_descriptors_and_both_confidences(setup: tuple[model.MASt3R, Sample]) -> None:
    net, sample = setup
    assert sample.prev is not None
    ref = hold_reference(net, net.new_prompt(4), sample.prev, sample.cur)
    assert set(ref) == {"pts", "log_conf", "desc", "log_desc_conf"}
    assert ref["desc"].shape[:3] == (2, H, W) and ref["log_conf"].shape == (2, H, W)
    for key in ("desc", "log_conf", "log_desc_conf"):
        out = {k: v.clone() for k, v in ref.items()}
        out[key] = out[key] + 0.1
        n = ref["desc"].shape[-1] if key == "desc" else 1
        assert math.isclose(float(feature_hold_loss(out, ref)), 0.01 * n, rel_tol=1e-4), key
    pts_only = {k: v + 1.0 for k, v in ref.items() if k == "pts"}
    with pytest.raises(TunerError, match="nothing|no descriptor"):
        feature_hold_loss(pts_only, ref)


def test_scale_hold_sees_a_shrinking_output_and_not_a_change_of_shape() -> None:
    pts = torch.rand(2, 6, 5, 3) + torch.tensor([0.0, 0.0, 1.0])
    assert math.isclose(float(scale_hold_loss(0.5 * pts, pts)), math.log(0.5) ** 2, rel_tol=1e-5)
    assert float(scale_hold_loss(pts, pts)) == 0.0


def test_tuner_reports_the_hold_and_the_paper_has_none(setup: tuple[model.MASt3R, Sample]) -> None:
    net, sample = setup
    tuner = PromptTuner(net, config=TuningConfig(n_tokens=4, mode="full", hold_weight=1.0, scale_hold_weight=1.0,
                                                 schedule="fixed", iters_per_keyframe=2))
    for kf in (sample.h1, sample.h2, sample.prev, sample.cur):
        assert kf is not None
        tuner.add_keyframe(kf_id=kf.kf_id, image=kf.image, pts=kf.pts, conf=kf.conf)
    stats = tuner.tune_keyframe(3)
    assert stats.accepted == 2 and stats.hold_first is not None and stats.scale_first is not None
    assert stats.hold_first < 1e-8 and stats.hold_last is not None and stats.hold_last > stats.hold_first
    paper = TuningConfig.paper()
    assert paper.hold_weight == 0.0 and paper.scale_hold_weight == 0.0
    with pytest.raises(TunerError, match="hold_weight"):
        TuningConfig(hold_weight=-1.0)


def _gated_tuner(net: model.MASt3R, sample: Sample, **kw: object) -> PromptTuner:
    tuner = PromptTuner(net, config=TuningConfig(n_tokens=4, mode="full", schedule="fixed", iters_per_keyframe=2,
                                                 gate=True, **kw))  # type: ignore[arg-type]
    for kf in (sample.h1, sample.h2, sample.prev, sample.cur):
        assert kf is not None
        tuner.add_keyframe(kf_id=kf.kf_id, image=kf.image, pts=kf.pts, conf=kf.conf)
    return tuner


@pytest.mark.parametrize("better", [False, True])
def test_gate_refuses_a_version_that_lowers_the_keyframe_quantity(setup: tuple[model.MASt3R, Sample],
                                                                   monkeypatch: pytest.MonkeyPatch,
                                                                   better: bool) -> None:
    net, sample = setup
    # the score the gate reads: a moved prompt scores lower (better=False) or higher (better=True) than the start
    monkeypatch.setattr("tuner.tuner.keyframe_score",
                        lambda net, prompt, frame, kf, **kw: (1.0 if better else -1.0) * float(prompt.detach().norm()))
    tuner = _gated_tuner(net, sample)
    start = tuner.latest.prompt.clone()
    stats = tuner.tune_keyframe(3)
    assert stats.accepted == 2 and stats.gate_current is not None and stats.gate_candidate is not None
    if better:
        assert stats.published and not stats.refused and tuner.version == 1
        assert not torch.equal(tuner.latest.prompt, start)
    else:
        assert stats.refused and not stats.published and tuner.version == 0 and tuner.refused_total == 1
        assert torch.equal(tuner._prompt.detach(), start)  # the update is undone, not kept unpublished
        assert not tuner._opt.state  # AdamW's state as before the update (none yet)


def test_gate_scores_the_newest_pair_as_the_tracker_does(setup: tuple[model.MASt3R, Sample]) -> None:
    net, sample = setup
    stats = _gated_tuner(net, sample, gate_tolerance=1.0).tune_keyframe(3)  # tolerance 1: never refuses
    assert stats.gate_current is not None and stats.gate_candidate is not None
    assert 0.0 <= stats.gate_current <= 1.0 and 0.0 <= stats.gate_candidate <= 1.0
    assert stats.published and not stats.refused
