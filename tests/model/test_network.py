"""Parity of the network with the official implementation's outputs (shared/fixtures/mast3r_tiny)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import model
from model.network import MASt3R
from tests.model.conftest import rel_err

FIELDS = ("pts3d", "conf", "desc", "desc_conf")


def ref_key(prefix: str, view: int, field: str, suffix: str = "") -> str:
    name = "pts3d_in_other_view" if (view == 2 and field == "pts3d") else field
    return f"{prefix}_view{view}_{name}{suffix}"


def with_prompt_mode(net: MASt3R, mode: str) -> MASt3R:
    """A network sharing ``net``'s weights with another prompt mode."""
    other = MASt3R.__new__(MASt3R)
    other.__dict__.update(net.__dict__)
    other.config = dataclasses.replace(net.config, prompt_mode=mode)
    for head in (other.downstream_head1, other.downstream_head2):
        assert head.cfg.prompt_mode in model.config.PROMPT_MODES
    return other


def images(ref, dtype=torch.float32):
    return (torch.from_numpy(ref["input_img1"]).to(dtype), torch.from_numpy(ref["input_img2"]).to(dtype))


def prompts(ref, dtype=torch.float32):
    return torch.from_numpy(ref["prompts"])[:, 0].to(dtype)  # (L, 1, P, D) Test3R layout -> (L, P, D)


@pytest.mark.parametrize("order", ["p12", "p21"])
def test_noprompt_float32(tiny_net, ref, order):
    i1, i2 = images(ref)
    a, b = (i1, i2) if order == "p12" else (i2, i1)
    views = tiny_net.pair(a, b)
    for v, view in enumerate(views, start=1):
        for f in FIELDS:
            assert rel_err(getattr(view, f), ref[ref_key(f"noprompt_{order}", v, f)]) <= 1e-4, (order, v, f)


def test_noprompt_float64(tiny_net64, ref):
    i1, i2 = images(ref, torch.float64)
    views = tiny_net64.pair(i1, i2)
    for v, view in enumerate(views, start=1):
        for f in FIELDS:
            out = getattr(view, f)
            assert out.dtype == torch.float64
            assert rel_err(out, ref[ref_key("noprompt_p12", v, f, "_f64")]) <= 1e-9, (v, f)


def test_intermediates_float32(tiny_net, ref):
    """Encoder tokens, positions and decoder layers match the official debug arrays (helps to localise bugs)."""
    i1, i2 = images(ref)
    f1, f2 = tiny_net.encode(i1), tiny_net.encode(i2)
    assert rel_err(f1.tokens, ref["dbg_p12_enc_feat1"]) <= 1e-5
    assert rel_err(f2.tokens, ref["dbg_p12_enc_feat2"]) <= 1e-5
    assert torch.equal(f1.pos, torch.from_numpy(ref["dbg_p12_pos1"]))
    dec1, dec2 = tiny_net._decode(f1, f2)
    assert len(dec1) == tiny_net.config.dec_depth + 1
    assert rel_err(torch.stack(dec1[1:]), ref["dbg_p12_dec1_layers"]) <= 1e-5
    assert rel_err(torch.stack(dec2[1:]), ref["dbg_p12_dec2_layers"]) <= 1e-5
    raw = tiny_net.downstream_head1.raw_dpt(dec1, grid=f1.grid)
    assert rel_err(raw, ref["dbg_p12_dpt_raw1"]) <= 1e-5


@pytest.mark.parametrize("mode", ["vpt", "t3r"])
def test_prompted_float32(tiny_net, ref, mode):
    net = with_prompt_mode(tiny_net, mode)
    i1, i2 = images(ref)
    views = net.pair(i1, i2, prompt=prompts(ref))
    for v, view in enumerate(views, start=1):
        for f in FIELDS:
            assert rel_err(getattr(view, f), ref[ref_key(f"{mode}_p12", v, f)]) <= 1e-4, (mode, v, f)


def test_vpt_is_default_and_differs_from_t3r(tiny_net, ref):
    assert tiny_net.config.prompt_mode == "vpt"
    i1, i2 = images(ref)
    v1, _ = tiny_net.pair(i1, i2, prompt=prompts(ref))
    assert rel_err(v1.pts3d, ref["t3r_p12_view1_pts3d"]) > 1e-2


def ttt_loss(net: MASt3R, prompt: torch.Tensor, i1: torch.Tensor, i2: torch.Tensor) -> torch.Tensor:
    """Test3R's loss for triplet (1, 2, 1): mean |pts3d_1(img1, img2) - pts3d_1(img1, img1)|."""
    f1 = net.encode(i1, prompt=prompt)
    f2 = net.encode(i2, prompt=prompt)
    a, _ = net.pointmap1(f1, f2)
    b, _ = net.pointmap1(f1, f1)
    return (a - b).abs().mean()


@pytest.mark.parametrize("mode", ["vpt", "t3r"])
def test_ttt_loss_and_grad_float32(tiny_net, ref, mode):
    net = with_prompt_mode(tiny_net, mode)
    i1, i2 = images(ref)
    p = prompts(ref).requires_grad_(True)
    loss = ttt_loss(net, p, i1, i2)
    loss.backward()
    assert abs(loss.item() - float(ref[f"{mode}_ttt_loss"])) <= 1e-5 * abs(float(ref[f"{mode}_ttt_loss"]))
    assert rel_err(p.grad, ref[f"{mode}_ttt_grad"][:, 0]) <= 2e-3
    assert all(q.grad is None for q in net.parameters())


@pytest.mark.parametrize("mode", ["vpt", "t3r"])
def test_ttt_loss_and_grad_float64(tiny_net64, ref, mode):
    net = with_prompt_mode(tiny_net64, mode)
    i1, i2 = images(ref, torch.float64)
    p = prompts(ref, torch.float64).requires_grad_(True)
    loss = ttt_loss(net, p, i1, i2)
    loss.backward()
    want = float(ref[f"{mode}_ttt_loss_f64"])
    assert abs(loss.item() - want) <= 1e-10 * abs(want)
    assert rel_err(p.grad, ref[f"{mode}_ttt_grad_f64"][:, 0]) <= 1e-8
    if mode == "t3r":
        assert torch.count_nonzero(p.grad[-1]) == 0  # Test3R never uses the last prompt layer


def test_pair_full_view1_matches_pointmap1(tiny_net, ref):
    i1, i2 = images(ref)
    v1, _ = tiny_net.pair(i1, i2)
    pts, conf = tiny_net.pointmap1(tiny_net.encode(i1), tiny_net.encode(i2))
    torch.testing.assert_close(pts, v1.pts3d, rtol=0, atol=1e-5 * float(v1.pts3d.abs().max()))
    torch.testing.assert_close(conf, v1.conf, rtol=1e-6, atol=0)


def test_split_path_equals_pair(tiny_net, ref):
    i1, i2 = images(ref)
    v1, v2 = tiny_net.pair(i1, i2)
    w1, w2 = tiny_net.decode(tiny_net.encode(i1), tiny_net.encode(i2))
    for f in FIELDS:
        a, b = getattr(v2, f), getattr(w2, f)
        assert float((a - b).abs().max()) <= 1e-5 * float(b.abs().max()), f
        a, b = getattr(v1, f), getattr(w1, f)
        assert float((a - b).abs().max()) <= 1e-5 * float(b.abs().max()), f


def test_outputs_are_finite_and_in_range(tiny_net, ref):
    i1, i2 = images(ref)
    for view in tiny_net.pair(i1, i2):
        assert view.conf.min() >= 1.0
        assert view.desc_conf.min() >= 0.0
        norms = view.desc.norm(dim=-1)
        assert np.allclose(norms.numpy(), 1.0, atol=1e-5)
        assert torch.isfinite(view.pts3d).all()
