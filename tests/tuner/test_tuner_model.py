"""The tuner on the real network (``test-small`` preset, seeded random weights) and real image sequences.

Checks of issue 7's "done when" list that do not need the trained demo network:
* the prompt gradient of the objective equals central finite differences (float64);
* every network parameter is bitwise unchanged after a tuning run;
* after tuning on the first half of a sequence, the local and global consistency losses measured without updating
  on the second half's keyframes are lower than with the zero prompt (on each test sequence; absolute and
  scale-free figures both);
* a prompt saved after one pass lowers the tuning loss at the first keyframes of a second pass.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import model
from tests.tuner.tuner_frames import load_frames
from tuner.config import TuningConfig
from tuner.evaluate import consistency_on_sequence
from tuner.inline import run_inline
from tuner.net import parameter_digest
from tuner.objective import Sample, consistency_losses
from tuner.prompt_io import load_prompt, save_prompt
from tuner.tuner import PromptTuner

W, H = 64, 48


@pytest.fixture(scope="module")
def small_net() -> model.MASt3R:
    torch.manual_seed(0)
    return model.MASt3R(model.get_preset("test-small")).eval()


def test_prompt_gradient_equals_finite_differences_float64(shared_dir: Path) -> None:
    torch.manual_seed(0)
    net = model.MASt3R(model.get_preset("test-small")).to(torch.float64).eval()
    frames = load_frames(shared_dir, kind="7scenes", start=0, count=4, stride=8, width=W, height=H,
                         dtype=torch.float64)
    # the literal Eq. 5 (global_scale_invariant weighs its L1 by a detached mean distance, so its gradient is
    # that of the loss with the weight held; tests/tuner/test_tuner_losses.py checks that form)
    tuner = PromptTuner(net, config=TuningConfig(n_tokens=4, global_scale_invariant=False))
    for i, f in enumerate(frames):
        with torch.no_grad():
            v1, _ = net.pair(f[None], frames[max(i - 1, 0)][None])
        pts = v1.pts3d[0].clone() * 1.1 + 0.01
        tuner.add_keyframe(kf_id=i, image=f, pts=pts, conf=v1.conf[0].clone())
    sample = Sample(cur=tuner.keyframe(3), prev=tuner.keyframe(2), h1=tuner.keyframe(0), h2=tuner.keyframe(1))
    gen = torch.Generator().manual_seed(1)
    p = (0.05 * torch.randn(net.new_prompt(4).shape, dtype=torch.float64, generator=gen)).requires_grad_(True)
    terms = consistency_losses(net, p, sample, config=tuner.config)
    assert terms.local is not None and terms.global_ is not None
    terms.total.backward()
    g = p.grad.clone()
    assert float(g.abs().sum()) > 0
    eps = 1e-6

    def total(q: torch.Tensor) -> float:
        with torch.no_grad():
            return float(consistency_losses(net, q, sample, config=tuner.config).total)

    for _ in range(3):  # random directions
        d = torch.randn(p.shape, dtype=torch.float64, generator=gen)
        fd = (total(p.detach() + eps * d) - total(p.detach() - eps * d)) / (2 * eps)
        assert fd == pytest.approx(float((g * d).sum()), rel=1e-5)
    for idx in [(0, 0, 0), (1, 2, 5)]:  # single entries
        e = torch.zeros_like(p)
        e[idx] = 1.0
        fd = (total(p.detach() + eps * e) - total(p.detach() - eps * e)) / (2 * eps)
        assert fd == pytest.approx(float(g[idx]), rel=1e-4, abs=1e-10)


def test_tuning_run_leaves_every_network_parameter_bitwise_unchanged(small_net: model.MASt3R,
                                                                     shared_dir: Path) -> None:
    frames = load_frames(shared_dir, kind="tum", start=0, count=5, stride=1, width=W, height=H)
    before = parameter_digest(small_net)
    tuner = PromptTuner(small_net, config=TuningConfig(iters_per_keyframe=2))
    res = run_inline(frames, tuner=tuner, keyframe_every=2)
    assert tuner.version == 2 and res.stats[-1].accepted == 2
    assert tuner.latest.norm > 0
    assert parameter_digest(small_net) == before
    assert all(p.grad is None for p in small_net.parameters())


SEQUENCES = {
    # kind, first frame, frames, stride (in stored frames), keyframe every
    "7scenes-redkitchen": ("7scenes", 0, 24, 4, 3),
    "7scenes-redkitchen-late": ("7scenes", 150, 24, 4, 3),
    "tum-fr3-office": ("tum", 0, 16, 1, 2),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SEQUENCES))
def test_tuning_on_first_half_lowers_consistency_losses_on_second_half(name: str, small_net: model.MASt3R,
                                                                       shared_dir: Path) -> None:
    kind, start, count, stride, kf_every = SEQUENCES[name]
    frames = load_frames(shared_dir, kind=kind, start=start, count=count, stride=stride, width=W, height=H)
    half = count // 2
    tuner = PromptTuner(small_net, config=TuningConfig(iters_per_keyframe=4))
    run_inline(frames[:half], tuner=tuner, keyframe_every=kf_every)
    assert tuner.version >= 2
    eval_from = -(-half // kf_every)  # first keyframe of the second half
    zero = consistency_on_sequence(small_net, frames, prompt=small_net.new_prompt(32), keyframe_every=kf_every,
                                   eval_from_kf=eval_from)
    tuned = consistency_on_sequence(small_net, frames, prompt=tuner.latest.prompt, keyframe_every=kf_every,
                                    eval_from_kf=eval_from)
    print(f"\n{name}: second-half consistency, zero prompt -> tuned prompt: "
          f"local {zero.local:.3e} -> {tuned.local:.3e} ({tuned.local / zero.local - 1:+.1%}), "
          f"global {zero.global_:.3e} -> {tuned.global_:.3e} ({tuned.global_ / zero.global_ - 1:+.1%}); "
          f"scale-free local {zero.local_rel:.3e} -> {tuned.local_rel:.3e}, "
          f"global {zero.global_rel:.3e} -> {tuned.global_rel:.3e}")
    assert tuned.local < zero.local and tuned.global_ < zero.global_
    assert tuned.local_rel < zero.local_rel and tuned.global_rel < zero.global_rel


@pytest.mark.slow
def test_saved_prompt_lowers_the_tuning_loss_of_a_second_pass(small_net: model.MASt3R, shared_dir: Path,
                                                              tmp_path: Path) -> None:
    frames = load_frames(shared_dir, kind="tum", start=0, count=12, stride=1, width=W, height=H)
    cfg = TuningConfig(iters_per_keyframe=4)
    first = PromptTuner(small_net, config=cfg)
    run_inline(frames, tuner=first, keyframe_every=2)
    path = save_prompt(tmp_path / "prompt.safetensors", first.latest)
    losses = {}
    for name, initial in (("zero", None), ("saved", load_prompt(path, like=small_net.new_prompt(32)))):
        again = PromptTuner(small_net, config=cfg, initial=initial)
        res = run_inline(frames[:7], tuner=again, keyframe_every=2)
        losses[name] = [s.total_first for s in res.stats]
    print(f"\nsecond pass, tuning loss at the first keyframes: zero {losses['zero']} saved {losses['saved']}")
    assert sum(losses["saved"]) < sum(losses["zero"])
    assert all(s < z for s, z in zip(losses["saved"], losses["zero"], strict=True))


def test_batched_forward_equals_the_plain_pairs(shared_dir: Path) -> None:
    """The batched encode/decode of one evaluation gives the same losses as running each pair with ``net.pair``."""
    from tuner.losses import global_loss, local_loss

    torch.manual_seed(0)
    net = model.MASt3R(model.get_preset("test-small")).to(torch.float64).eval()
    frames = load_frames(shared_dir, kind="tum", start=0, count=4, stride=3, width=W, height=H, dtype=torch.float64)
    tuner = PromptTuner(net, config=TuningConfig(n_tokens=4))
    for i, f in enumerate(frames):
        tuner.add_keyframe(kf_id=i, image=f, pts=torch.full((H, W, 3), 0.5, dtype=torch.float64))
    sample = Sample(cur=tuner.keyframe(3), prev=tuner.keyframe(2), h1=tuner.keyframe(1), h2=tuner.keyframe(0))
    p = 0.1 * torch.randn(net.new_prompt(4).shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        terms = consistency_losses(net, p, sample, config=tuner.config)
        prev_cur = net.pair(frames[2][None], frames[3][None], prompt=p)[0].pts3d[0]
        cur_h1 = net.pair(frames[3][None], frames[1][None], prompt=p)[0].pts3d[0]
        cur_h2 = net.pair(frames[3][None], frames[0][None], prompt=p)[0].pts3d[0]
    assert float(terms.local) == pytest.approx(float(local_loss(prev_cur, sample.prev.pts)), rel=1e-10)
    assert float(terms.global_) == pytest.approx(float(global_loss(cur_h1, cur_h2)), rel=1e-10)
