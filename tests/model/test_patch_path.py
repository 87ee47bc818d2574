"""The demo-only patch descriptor path (``desc_patch``), its PCA initialisation and the detached confidence head."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

import model
from model.config import MASt3RConfig
from model.errors import ConfigError
from model.pixel_branch import pca_patch_filters
from tests.model.test_pixel_branch import TINY, _images, _net

PIXB = replace(TINY, pixel_branch=8, desc_upsample="bilinear")
PATCH = replace(PIXB, desc_patch=5, desc_conf_head="detached", desc_token_scale=0.5)


def test_pca_filters_are_the_principal_components_of_mean_free_patches():
    gen = torch.Generator().manual_seed(0)
    imgs = torch.rand(3, 3, 12, 14, generator=gen) * 2 - 1
    weight, evals = pca_patch_filters(imgs, kernel=3, n_filters=6)
    assert weight.shape == (6, 3, 3, 3) and evals.shape == (6,)
    # by hand: every 3x3 patch, each channel's own mean removed, covariance, eigenvectors (numpy)
    x = imgs.double().numpy()
    patches = []
    for b in range(3):
        for i in range(10):
            for j in range(12):
                p = x[b, :, i:i + 3, j:j + 3].reshape(3, 9)
                patches.append((p - p.mean(1, keepdims=True)).reshape(-1))
    p = np.stack(patches)
    cov = p.T @ p / len(p)
    ev, vec = np.linalg.eigh(cov)
    top = vec[:, ::-1][:, :6].T
    assert np.allclose(evals.numpy(), ev[::-1][:6], rtol=1e-4, atol=1e-7)
    w = weight.reshape(6, -1).double().numpy()
    assert np.allclose(np.abs((w * top).sum(1)), 1.0, atol=1e-4)  # the same axes (up to sign)
    assert np.allclose(w @ w.T, np.eye(6), atol=1e-5)  # orthonormal
    assert np.allclose(weight.sum(dim=(2, 3)).numpy(), 0.0, atol=1e-5)  # blind to each channel's local offset
    assert torch.all(evals[:-1] >= evals[1:])


def test_pca_filters_refuse_bad_sizes():
    imgs = torch.zeros(1, 3, 8, 8)
    with pytest.raises(ValueError, match="odd"):
        pca_patch_filters(imgs, kernel=4, n_filters=2)
    with pytest.raises(ValueError, match="exceeds"):
        pca_patch_filters(imgs, kernel=1, n_filters=4)


def test_descriptor_is_the_normalised_sum_of_the_scaled_token_path_and_the_patch_path():
    img1, img2 = _images()
    net = _net(PATCH)
    feat = net.encode(img1)
    assert feat.pixels.shape == (2, 8 + PATCH.desc_dim, 32, 48)
    patch = torch.nn.functional.conv2d(img1, net.patch_desc.conv.weight, padding=2)
    assert torch.allclose(feat.pixels[:, 8:], patch, atol=1e-5)
    v1, _ = net.pair(img1, img2)
    dec1, _ = net._decode(net.encode(img1), net.encode(img2))
    head = net.downstream_head1
    local = head.local_fuse(torch.nn.functional.interpolate(
        head.head_local_features(torch.cat((dec1[0], dec1[-1]), -1)).transpose(1, 2).reshape(2, -1, 2, 3),
        scale_factor=16, mode="bilinear", align_corners=False), feat.pixels[:, :8])
    raw = 0.5 * local[:, :PATCH.desc_dim] + patch
    expect = (raw / raw.norm(dim=1, keepdim=True)).permute(0, 2, 3, 1)
    assert torch.allclose(v1.desc, expect, atol=1e-4)
    # with the token path scaled to 0 the descriptor is the patch path alone
    zero = _net(replace(PATCH, desc_token_scale=0.0))
    zero.load_state_dict(net.state_dict())
    z1, _ = zero.pair(img1, img2)
    assert torch.allclose(z1.desc, (patch / patch.norm(dim=1, keepdim=True)).permute(0, 2, 3, 1), atol=1e-5)


def test_detached_confidence_head_leaves_descriptor_gradients_unchanged():
    img1, img2 = _images()
    net = _net(PATCH)
    net.requires_grad_(True).train()
    v1, v2 = net.pair(img1, img2)
    (v1.desc_conf.sum() + v2.desc_conf.sum()).backward()
    for name, p in net.named_parameters():
        if ".desc_conf_head." in name:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
        else:
            assert p.grad is None or p.grad.abs().sum() == 0, name
    # and a descriptor loss gives exactly the same gradients with or without a confidence term added
    net.zero_grad(set_to_none=True)
    v1, v2 = net.pair(img1, img2)
    (v1.desc[..., 0].sum()).backward()
    g_desc = {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}
    net.zero_grad(set_to_none=True)
    v1, v2 = net.pair(img1, img2)
    (v1.desc[..., 0].sum() + 3.0 * v1.desc_conf.log().sum()).backward()
    for n, g in g_desc.items():
        if ".desc_conf_head." not in n:  # (the head itself learns from the confidence term, nothing else does)
            assert torch.equal(net.get_parameter(n).grad, g), n


def test_shared_head_is_the_official_layout_and_the_flags_are_checked():
    assert not any(".desc_conf_head." in k or k.startswith("patch_desc.") for k in _net(PIXB).state_dict())
    with pytest.raises(ConfigError, match="odd"):
        replace(PIXB, desc_patch=4)
    with pytest.raises(ConfigError, match="pixel_branch"):
        replace(TINY, desc_patch=9)
    with pytest.raises(ConfigError, match="desc_conf_head"):
        replace(PIXB, desc_conf_head="elsewhere")
    with pytest.raises(ConfigError, match="refine_radius"):
        replace(PIXB, refine_radius=0)
    assert MASt3RConfig().desc_patch == 0 and MASt3RConfig().refine_radius is None


def test_checkpoint_round_trip_keeps_the_patch_path_and_refinement_settings(tmp_path):
    cfg = replace(PATCH, refine_radius=2, refine_dilation_max=3)
    net = _net(cfg)
    w, _ = model.save_checkpoint(net, tmp_path / "net.safetensors")
    back = model.load_checkpoint(w)
    assert back.config == cfg
    img1, img2 = _images()
    a, _ = net.pair(img1, img2)
    b, _ = back.pair(img1, img2)
    assert torch.allclose(a.desc, b.desc, atol=1e-6) and torch.allclose(a.desc_conf, b.desc_conf, atol=1e-6)
