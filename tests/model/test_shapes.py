"""Shapes: landscape/portrait, pairs of different shapes, batching, odd token grids, bad images."""

from __future__ import annotations

import pytest
import torch

import model


def _img(b, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g) * 2 - 1


def _check(view, b, h, w, desc_dim):
    assert view.pts3d.shape == (b, h, w, 3)
    assert view.conf.shape == (b, h, w) and view.desc_conf.shape == (b, h, w)
    assert view.desc.shape == (b, h, w, desc_dim)
    assert torch.isfinite(view.pts3d).all()


@pytest.mark.parametrize("h1, w1, h2, w2", [(32, 48, 32, 48), (48, 32, 48, 32), (32, 48, 48, 32), (80, 48, 32, 64)])
def test_pair_shapes(small_net, h1, w1, h2, w2):
    v1, v2 = small_net.pair(_img(2, h1, w1), _img(2, h2, w2, seed=1))
    _check(v1, 2, h1, w1, small_net.config.desc_dim)
    _check(v2, 2, h2, w2, small_net.config.desc_dim)


def test_odd_token_grid(small_net):
    # 5x3 tokens: the DPT's stride-2 stage rounds up and refinenet4's output is cropped.
    v1, v2 = small_net.pair(_img(1, 80, 48), _img(1, 80, 48, seed=1))
    _check(v1, 1, 80, 48, small_net.config.desc_dim)


def test_batched_pairs_equal_single_pairs(small_net):
    a, b = _img(3, 32, 48), _img(3, 32, 48, seed=1)
    v1, v2 = small_net.pair(a, b)
    for i in range(3):
        w1, w2 = small_net.pair(a[i : i + 1], b[i : i + 1])
        torch.testing.assert_close(v1.pts3d[i : i + 1], w1.pts3d, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(v2.desc[i : i + 1], w2.desc, rtol=1e-5, atol=1e-5)


def test_portrait_is_not_transposed_landscape(small_net):
    img = _img(1, 32, 48)
    v_land, _ = small_net.pair(img, img)
    v_port, _ = small_net.pair(img.transpose(2, 3), img.transpose(2, 3))
    assert v_port.pts3d.shape == (1, 48, 32, 3)
    assert v_land.pts3d.shape == (1, 32, 48, 3)


def test_features_api(small_net):
    imgs = _img(2, 32, 48)
    feat = small_net.encode(imgs)
    cfg = small_net.config
    assert feat.tokens.shape == (2, 6, cfg.enc_embed_dim) and feat.grid == (2, 3) and feat.image_shape == (32, 48)
    assert feat.pos.shape == (2, 6, 2) and feat.pos[0, 4].tolist() == [1, 1]
    one = feat.select(1)
    assert len(one) == 1
    both = model.Features.stack([feat.select(0), one])
    assert torch.equal(both.tokens, feat.tokens)
    with pytest.raises(model.ModelInputError, match="equal token grids"):
        model.Features.stack([feat, small_net.encode(_img(1, 48, 32))])
    with pytest.raises(model.ModelInputError, match="same batch size"):
        small_net.decode(feat, one)


@pytest.mark.parametrize("bad, match", [
    (torch.zeros(1, 3, 30, 48), "multiples of 16"),
    (torch.zeros(1, 1, 32, 48), r"\[B, 3, H, W\]"),
    (torch.zeros(3, 32, 48), r"\[B, 3, H, W\]"),
    (torch.zeros(1, 3, 32, 48, dtype=torch.uint8), "float"),
    ("image", "torch.Tensor"),
])
def test_bad_images_rejected(small_net, bad, match):
    with pytest.raises(model.ModelInputError, match=match):
        small_net.encode(bad)


def test_pair_batch_mismatch(small_net):
    with pytest.raises(model.ModelInputError, match="same batch size"):
        small_net.pair(_img(2, 32, 48), _img(1, 32, 48))


def test_autocast_setting(small_net):
    with pytest.raises(model.ModelInputError, match="autocast"):
        small_net.set_autocast(torch.float32)


def test_cpu_bf16_autocast_keeps_heads_fp32():
    torch.manual_seed(1)
    net = model.MASt3R(model.get_preset("test-small")).set_autocast(torch.bfloat16)
    v1, _ = net.pair(_img(1, 32, 48), _img(1, 32, 48, seed=1))
    assert v1.pts3d.dtype == torch.float32 and torch.isfinite(v1.pts3d).all()
    ref1, _ = net.set_autocast(None).pair(_img(1, 32, 48), _img(1, 32, 48, seed=1))
    assert (v1.pts3d - ref1.pts3d).abs().max() <= 0.1 * ref1.pts3d.abs().max()


def test_channels_last_dpt_same_values(small_net):
    a, b = _img(1, 48, 64), _img(1, 48, 64, seed=1)
    v_cl, _ = small_net.pair(a, b)
    heads = (small_net.downstream_head1, small_net.downstream_head2)
    try:
        for h in heads:
            h.dpt.channels_last = False
        v_nchw, _ = small_net.pair(a, b)
    finally:
        for h in heads:
            h.dpt.channels_last = True
    torch.testing.assert_close(v_cl.pts3d, v_nchw.pts3d, rtol=1e-5, atol=1e-5 * float(v_nchw.pts3d.abs().max()))
    assert small_net.downstream_head1.dpt.head[2].weight.is_contiguous(memory_format=torch.channels_last)
