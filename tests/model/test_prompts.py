"""Visual prompts: shapes, validation, frozen network, version tagging of cached features."""

from __future__ import annotations

import pytest
import torch

import model
from model.prompts import prompt_tag


def _imgs(b=1, h=32, w=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g) * 2 - 1, torch.rand(b, 3, h, w, generator=g) * 2 - 1


def test_new_prompt_is_zeros_on_network_device(small_net):
    p = small_net.new_prompt(5)
    cfg = small_net.config
    assert p.shape == (cfg.enc_depth, 5, cfg.enc_embed_dim)
    assert p.dtype == small_net.dtype and p.device == small_net.device
    assert torch.count_nonzero(p) == 0
    assert small_net.new_prompt().shape[1] == 32
    with pytest.raises(model.ModelInputError, match="positive integer"):
        small_net.new_prompt(0)


def test_a_network_may_name_its_own_prompt_size():
    """``MASt3RConfig.prompt_tokens`` is the count of ``new_prompt()`` (None: the paper's 32); an explicit count
    wins; the bundled demo network asks for 2 (the paper's share of its 48 patch tokens)."""
    from dataclasses import replace

    from app import demo

    net = model.MASt3R(replace(model.get_preset("test-small"), prompt_tokens=3))
    assert net.new_prompt().shape[1] == 3 and net.new_prompt(5).shape[1] == 5
    with pytest.raises(model.ConfigError, match="prompt_tokens"):
        replace(model.get_preset("test-small"), prompt_tokens=0)
    if demo.demo_checkpoint() is None:
        pytest.skip("bundled demo network not installed")
    demo_net = model.load_checkpoint(demo.demo_checkpoint())
    assert demo_net.config.prompt_tokens == 2 and demo_net.new_prompt().shape[1] == 2


def test_network_parameters_frozen(small_net, tiny_net):
    for net in (small_net, tiny_net):
        assert not any(p.requires_grad for p in net.parameters())


def test_prompt_optimisation_never_changes_weights(small_net):
    before = {k: v.clone() for k, v in small_net.state_dict().items()}
    prompt = small_net.new_prompt(4).requires_grad_(True)
    opt = torch.optim.AdamW([prompt], lr=1e-2, betas=(0.9, 0.95), weight_decay=0.0)
    i1, i2 = _imgs()
    losses = []
    for _ in range(4):
        f1, f2 = small_net.encode(i1, prompt=prompt), small_net.encode(i2, prompt=prompt)
        a, _ = small_net.pointmap1(f1, f2)
        b, _ = small_net.pointmap1(f1, f1)
        v1, v2 = small_net.decode(f1, f2)  # the full path too (desc MLP, head 2)
        loss = (a - b).abs().mean() + 1e-3 * (v2.desc * v1.desc).sum(-1).mean() + 1e-3 * v2.conf.mean()
        opt.zero_grad()
        loss.backward()
        assert prompt.grad is not None and torch.count_nonzero(prompt.grad) > 0
        opt.step()
        losses.append(loss.item())
    assert torch.count_nonzero(prompt) > 0
    after = small_net.state_dict()
    for k, v in before.items():
        assert torch.equal(v, after[k]), k  # bitwise
    assert all(p.grad is None for p in small_net.parameters())


def test_prompt_changes_output_and_none_differs_from_zero(small_net):
    i1, i2 = _imgs()
    base, _ = small_net.pair(i1, i2)
    again, _ = small_net.pair(i1, i2, prompt=None)
    assert torch.equal(base.pts3d, again.pts3d)
    zero, _ = small_net.pair(i1, i2, prompt=small_net.new_prompt(3))
    assert not torch.allclose(zero.pts3d, base.pts3d)  # prompt tokens take part in attention


def test_vpt_uses_every_prompt_layer(small_net):
    i1, i2 = _imgs()
    p = small_net.new_prompt(2).normal_().requires_grad_(True)
    a, _ = small_net.pointmap1(small_net.encode(i1, prompt=p), small_net.encode(i2, prompt=p))
    a.square().mean().backward()
    assert all(torch.count_nonzero(p.grad[i]) > 0 for i in range(p.shape[0]))


@pytest.mark.parametrize("bad, match", [
    (torch.zeros(2, 4, 64), "shape"),
    (torch.zeros(3, 4, 63), "shape"),
    (torch.zeros(3, 0, 64), "shape"),
    (torch.zeros(3, 4, 64, dtype=torch.int64), "floating"),
    ("prompt", "torch.Tensor"),
])
def test_bad_prompt_rejected(small_net, bad, match):
    i1, _ = _imgs()
    with pytest.raises(model.ModelInputError, match=match):
        small_net.encode(i1, prompt=bad)


def test_features_carry_prompt_version(small_net):
    i1, i2 = _imgs()
    p = small_net.new_prompt(2)
    f_none = small_net.encode(i1)
    f_v1 = small_net.encode(i1, prompt=p, prompt_version=1)
    f_v2 = small_net.encode(i2, prompt=p, prompt_version=2)
    assert f_none.prompt is None and f_v1.prompt == ("version", 1)
    with pytest.raises(model.ModelInputError, match="different prompts"):
        small_net.decode(f_v1, f_v2)
    with pytest.raises(model.ModelInputError, match="different prompts"):
        small_net.decode(f_none, f_v1)
    small_net.decode(f_v1, small_net.encode(i2, prompt=p, prompt_version=1))


def test_anonymous_prompt_tag_changes_on_inplace_update():
    p = torch.zeros(2, 3, 4)
    t0 = prompt_tag(p, None)
    p.add_(1.0)
    assert prompt_tag(p, None) != t0
    assert prompt_tag(None, 7) is None


def test_inference_mode_only_without_grad(small_net):
    i1, i2 = _imgs()
    v1, _ = small_net.pair(i1, i2)
    assert v1.pts3d.is_inference()
    p = small_net.new_prompt(2).requires_grad_(True)
    w1, _ = small_net.pair(i1, i2, prompt=p)
    assert not w1.pts3d.is_inference() and w1.pts3d.requires_grad
    with torch.no_grad():
        x1, _ = small_net.pair(i1, i2, prompt=p)
    assert not x1.pts3d.requires_grad
