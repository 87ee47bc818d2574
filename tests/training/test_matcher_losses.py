"""The official descriptor-confidence loss and the matcher-window descriptor loss of the demo fine-tune."""

from __future__ import annotations

import math

import torch

from training.losses import matcher_descriptor_loss, official_q_loss, window_ce


def test_official_q_loss_by_hand():
    # CE 2, confidences 4 and 6: Q = mean = 5, loss = CE * Q - 10 log Q = 10 - 10 log 5
    loss = official_q_loss(torch.tensor([2.0]), torch.tensor([4.0]), torch.tensor([6.0]), alpha=10.0)
    assert math.isclose(float(loss), 10.0 - 10.0 * math.log(5.0), rel_tol=1e-6)
    # masked mean over two correspondences, the second one masked out
    loss = official_q_loss(torch.tensor([2.0, 7.0]), torch.tensor([4.0, 1.0]), torch.tensor([6.0, 1.0]),
                           weight=torch.tensor([1.0, 0.0]))
    assert math.isclose(float(loss), 10.0 - 10.0 * math.log(5.0), rel_tol=1e-6)


def test_official_q_loss_is_minimal_at_alpha_over_ce_and_never_moves_the_ce():
    ce = torch.tensor([0.5, 2.0, 8.0], requires_grad=True)
    logq = torch.zeros(3, requires_grad=True)
    opt = torch.optim.SGD([logq], lr=0.05)
    for _ in range(2000):
        opt.zero_grad()
        q = logq.exp()
        official_q_loss(ce, q, q, alpha=10.0).backward()
        opt.step()
    assert torch.allclose(logq.exp(), 10.0 / ce.detach(), rtol=1e-3)
    assert ce.grad is None  # the CE is detached: the confidence loss cannot move the descriptors


def test_window_ce_of_identical_descriptors_is_log_of_the_candidates_inside():
    h, w, f = 9, 11, 4
    d = torch.nn.functional.normalize(torch.ones(1, h * w, f), dim=-1)
    rows = torch.tensor([[4 * w + 5, 0]])  # a centre pixel (all 49 candidates inside) and a corner (16 inside)
    ce = window_ce(d, d, rows, rows, height=h, width=w, radius=3, dilation=1, sigma=1.0, temperature=0.05)
    assert torch.allclose(ce[0], torch.tensor([math.log(49), math.log(16)]), atol=1e-5)


def test_window_ce_candidates_are_the_refinement_grid_at_a_dilation():
    # one-hot descriptors per pixel: only the true match scores; its CE is the soft target's cross-entropy
    h, w = 21, 21
    d = torch.eye(h * w)[None]
    centre = torch.tensor([[10 * w + 10]])
    ce1 = window_ce(d, d, centre, centre, height=h, width=w, radius=2, dilation=1, sigma=1e-3, temperature=0.01)
    assert float(ce1) < 1e-3  # sharp target on the true match, descriptor right: zero loss
    # a dilation-3 grid holds the pixels 3 apart: a match 1 pixel off is not a candidate and cannot be found
    off = torch.tensor([[10 * w + 11]])
    ce3 = window_ce(d, d, centre, off, height=h, width=w, radius=2, dilation=3, sigma=1e-3, temperature=0.01)
    assert float(ce3) > 1.0


def test_matcher_descriptor_loss_prefers_descriptors_that_agree_at_the_true_match():
    gen = torch.Generator().manual_seed(0)
    b, h, w, f = 2, 16, 20, 24
    corr = torch.arange(h * w).repeat(b, 1)  # identity correspondences
    smooth = torch.nn.functional.avg_pool2d(torch.randn(b, f, h + 2, w + 2, generator=gen), 3, stride=1)
    d1 = torch.nn.functional.normalize(smooth.permute(0, 2, 3, 1), dim=-1)
    shifted = torch.roll(d1, shifts=2, dims=2)  # view 2's descriptors 2 pixels off
    q = torch.full((b, h, w), 2.0)
    good, mg = matcher_descriptor_loss(d1, d1, q, q, corr, radius=3, dilation_max=3, gen=gen)
    bad, mb = matcher_descriptor_loss(d1, shifted, q, q, corr, radius=3, dilation_max=3, gen=gen)
    assert float(mg["fine"]) < float(mb["fine"]) and float(good) < float(bad)
    assert float(mg["acc"]) > 0.9 > 0.2 > float(mb["acc"])
    assert float(mg["nce"]) < float(mb["nce"])
