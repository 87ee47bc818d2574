"""The tuner's precision and memory options (``tuning.autocast``, ``tuning.checkpointing``) on the real network
(``test-small`` preset, seeded random weights): checkpointing keeps the gradients and saves activations, bf16
autocast runs the update in bf16 with a float32 prompt, and the network's own settings come back after an update."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import model
from model.run_config import ModelConfig
from tests.tuner.tuner_frames import load_frames
from tuner.config import TunerError, TuningConfig
from tuner.objective import Sample, consistency_losses
from tuner.tuner import PromptTuner
from tuner.worker import build_tuner

W, H = 64, 48


@pytest.fixture(scope="module")
def frames(shared_dir: Path) -> list[torch.Tensor]:
    return load_frames(shared_dir, kind="7scenes", start=0, count=4, stride=8, width=W, height=H)


def _net() -> model.MASt3R:
    torch.manual_seed(0)
    return model.MASt3R(model.get_preset("test-small")).eval()


def _tuner(net: model.MASt3R, frames: list[torch.Tensor], **config: object) -> PromptTuner:
    tuner = PromptTuner(net, config=TuningConfig(n_tokens=4, iters_per_keyframe=2, lr=1e-2, **config))
    for i, f in enumerate(frames):
        with torch.no_grad():
            v1, _ = net.pair(f[None], frames[max(i - 1, 0)][None])
        tuner.add_keyframe(kf_id=i, image=f, pts=v1.pts3d[0].clone() * 1.1 + 0.01, conf=v1.conf[0].clone())
    return tuner


def _grad_and_saved_bytes(tuner: PromptTuner, prompt: torch.Tensor) -> tuple[torch.Tensor, float, int]:
    """Prompt gradient, total loss and the bytes of the tensors autograd saved (parameters excluded) for one
    evaluation of the objective on keyframe 3 (local + global terms)."""
    sample = Sample(cur=tuner.keyframe(3), prev=tuner.keyframe(2), h1=tuner.keyframe(0), h2=tuner.keyframe(1))
    params = {p.untyped_storage().data_ptr() for p in tuner.net.parameters()}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        ptr = t.untyped_storage().data_ptr()
        if ptr not in params:
            seen[ptr] = max(seen.get(ptr, 0), t.untyped_storage().nbytes())
        return t

    p = prompt.clone().requires_grad_(True)
    with tuner.network_options(), torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        terms = consistency_losses(tuner.net, p, sample, config=tuner.config)
        terms.total.backward()
    return p.grad.clone(), float(terms.total.detach()), sum(seen.values())


def test_checkpointing_gives_the_same_gradient_and_saves_activations(frames) -> None:
    net = _net()
    prompt = 0.05 * torch.randn(net.new_prompt(4).shape, generator=torch.Generator().manual_seed(1))
    g_plain, loss_plain, bytes_plain = _grad_and_saved_bytes(_tuner(net, frames), prompt)
    g_ckpt, loss_ckpt, bytes_ckpt = _grad_and_saved_bytes(_tuner(net, frames, checkpointing=True), prompt)
    assert float(g_plain.abs().sum()) > 0
    assert loss_ckpt == pytest.approx(loss_plain, rel=1e-6)
    assert torch.allclose(g_ckpt, g_plain, rtol=1e-4, atol=1e-6 * float(g_plain.abs().max()))
    assert bytes_ckpt < 0.5 * bytes_plain, (bytes_ckpt, bytes_plain)
    assert net.checkpointing is False  # the update's setting is not left on the (possibly shared) network


def test_bf16_autocast_update_runs_in_bf16_and_changes_the_float32_prompt(frames) -> None:
    net = _net()
    plain = _tuner(net, frames)
    half = _tuner(net, frames, autocast="bfloat16")
    start = half.latest.prompt.clone()
    stats = half.tune_keyframe(3)
    assert stats.accepted == 2 and stats.published
    assert half.latest.prompt.dtype == torch.float32 and half._prompt.dtype == torch.float32
    assert not torch.equal(half.latest.prompt, start)
    assert torch.isfinite(half.latest.prompt).all()
    ref = plain.tune_keyframe(3)
    # the same first loss up to bf16 rounding, but not bitwise: the forward ran in bf16
    assert stats.total_first != ref.total_first
    assert stats.total_first == pytest.approx(ref.total_first, rel=0.05)
    assert net.autocast_dtype is None  # restored after the update


def test_model_autocast_follows_the_network_and_an_explicit_one_overrides_it(frames) -> None:
    net = _net()
    follow, forced = _tuner(net, frames), _tuner(net, frames, autocast="none")  # the same keyframes
    full = follow.measure(3)["local"]
    net.set_autocast(torch.bfloat16)  # as the tracker's network with model.autocast bfloat16
    half = follow.measure(3)["local"]
    assert forced.measure(3)["local"] == full != half
    assert net.autocast_dtype is torch.bfloat16  # restored after the float32 measurement


def test_build_tuner_applies_the_model_sections_autocast(tmp_path: Path) -> None:
    ckpt, _ = model.save_checkpoint(_net(), tmp_path / "net.safetensors")
    tuner = build_tuner(model_config=ModelConfig(checkpoint=str(ckpt), device="cpu", autocast="bfloat16"),
                        tuning=TuningConfig())
    assert tuner.net.autocast_dtype is torch.bfloat16


def test_options_that_need_the_model_network_are_refused_on_another() -> None:
    from tests.tuner.tuner_toynet import ToyNet  # lazy: only this test uses the toy network

    with pytest.raises(TunerError, match="checkpointing"):
        PromptTuner(ToyNet(dim=16, depth=2, patch=8, seed=0), config=TuningConfig(checkpointing=True))
    with pytest.raises(TunerError, match="autocast"):
        TuningConfig(autocast="float64")  # type: ignore[arg-type]
