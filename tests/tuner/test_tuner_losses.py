"""Unit tests of the consistency losses (Eq. 4, Eq. 5) and their reductions and masks."""

from __future__ import annotations

import math

import pytest
import torch

from tuner.config import TunerError, TuningConfig
from tuner.losses import global_loss, local_loss, local_valid_mask, masked_l1, median_scale


def test_masked_l1_sum_and_mean_match_hand_computation() -> None:
    a = torch.zeros(2, 2, 3)
    b = torch.tensor([[[1.0, -2.0, 0.5], [0.0, 0.0, 0.0]], [[3.0, 0.0, 0.0], [-1.0, -1.0, -1.0]]])
    # per-pixel L1: 3.5, 0, 3, 3
    assert float(masked_l1(a, b, reduction="sum")) == pytest.approx(9.5)
    assert float(masked_l1(a, b, reduction="mean")) == pytest.approx(9.5 / 4)
    valid = torch.tensor([[True, False], [True, False]])
    assert float(masked_l1(a, b, valid=valid, reduction="sum")) == pytest.approx(6.5)
    assert float(masked_l1(a, b, valid=valid, reduction="mean")) == pytest.approx(6.5 / 2)
    w = torch.tensor([[2.0, 1.0], [0.0, 1.0]])
    assert float(masked_l1(a, b, weight=w, reduction="sum")) == pytest.approx(7.0 + 3.0)


def test_masked_pixels_with_nan_do_not_poison_value_or_gradient() -> None:
    pred = torch.ones(3, 4, 3, requires_grad=True)
    fused = torch.zeros(3, 4, 3)
    fused[0, 0] = float("nan")
    fused[1, 1, 2] = float("inf")
    conf = torch.full((3, 4), 2.0)
    conf[2, 3] = 0.0  # never fused: no pseudo ground truth
    loss = local_loss(pred, fused, conf, min_conf=0.0, reduction="mean")
    assert math.isfinite(float(loss.detach()))
    assert float(loss.detach()) == pytest.approx(3.0)  # every valid pixel is at L1 distance 3
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    assert pred.grad[0, 0].abs().sum() == 0 and pred.grad[2, 3].abs().sum() == 0
    assert int(local_valid_mask(fused, conf, min_conf=0.0).sum()) == 12 - 3


def test_paper_behaviour_keeps_every_finite_pixel() -> None:
    fused = torch.zeros(2, 2, 3)
    conf = torch.tensor([[0.0, 1.0], [5.0, -1.0]])
    assert int(local_valid_mask(fused, conf, min_conf=-math.inf).sum()) == 4
    cfg = TuningConfig.paper()
    assert cfg.reduction == "sum" and cfg.local_min_conf == -math.inf and not cfg.global_conf_weighted


def test_local_loss_detaches_the_pseudo_ground_truth() -> None:
    pred = torch.randn(4, 5, 3, requires_grad=True)
    fused = torch.randn(4, 5, 3, requires_grad=True)
    local_loss(pred, fused).backward()
    assert pred.grad is not None and fused.grad is None


def test_global_loss_is_symmetric_and_zero_on_identical_predictions() -> None:
    a, b = torch.randn(1, 4, 5, 3), torch.randn(1, 4, 5, 3)
    assert float(global_loss(a, b)) == pytest.approx(float(global_loss(b, a)))
    assert float(global_loss(a, a.clone())) == 0.0
    ca, cb = torch.rand(1, 4, 5) + 1, torch.rand(1, 4, 5) + 1
    weighted = global_loss(a, b, conf_h1=ca, conf_h2=cb, conf_weighted=True)
    assert math.isfinite(float(weighted)) and float(weighted) != pytest.approx(float(global_loss(a, b)))
    with pytest.raises(TunerError, match="conf_h1"):
        global_loss(a, b, conf_weighted=True)


def test_scale_invariant_global_loss_has_no_gradient_along_a_common_scale() -> None:
    """Eq. 5 literally falls in proportion when both predictions shrink (the prompt learned to shrink the network's
    output); the invariant form does not move along a common scale, is zero for copies that differ only by scale,
    and equals Eq. 5 when the two predictions share their mean distance."""
    g = torch.Generator().manual_seed(3)
    a = torch.randn(1, 4, 5, 3, generator=g) + torch.tensor([0.0, 0.0, 3.0])
    b = torch.randn(1, 4, 5, 3, generator=g) + torch.tensor([0.0, 0.0, 3.0])
    for invariant, expect_zero in ((False, False), (True, True)):
        s = torch.ones((), requires_grad=True)
        loss = global_loss(s * a, s * b, scale_invariant=invariant)
        (grad,) = torch.autograd.grad(loss, s)
        if expect_zero:
            assert abs(float(grad)) < 1e-5 * float(loss)
        else:  # d/ds (s * L) = L at s = 1
            assert float(grad) == pytest.approx(float(loss), rel=1e-5)
    assert float(global_loss(a, 0.5 * a, scale_invariant=True)) == pytest.approx(0.0, abs=1e-6)
    assert float(global_loss(a, 0.5 * a)) > 0.1
    from tuner.losses import mean_distance

    b_same = b * (mean_distance(a) / mean_distance(b))[..., None, None, None]  # same mean distance as a
    assert float(global_loss(a, b_same, scale_invariant=True)) == pytest.approx(float(global_loss(a, b_same)),
                                                                                rel=1e-5)
    assert not TuningConfig().global_scale_invariant and not TuningConfig.paper().global_scale_invariant


def test_median_scale_aligns_a_scaled_copy() -> None:
    pred = torch.randn(6, 7, 3)
    valid = torch.ones(6, 7, dtype=torch.bool)
    s = median_scale(pred, pred * 0.25, valid)
    assert float(s) == pytest.approx(4.0)
    assert float(local_loss(pred, pred * 0.25, align_scale=True)) == pytest.approx(0.0, abs=1e-5)


def test_shape_errors_are_clear() -> None:
    with pytest.raises(TunerError, match="same shape"):
        masked_l1(torch.zeros(2, 2, 3), torch.zeros(2, 3, 3))
    with pytest.raises(TunerError, match="mask shape"):
        masked_l1(torch.zeros(2, 2, 3), torch.zeros(2, 2, 3), valid=torch.ones(3, 3, dtype=torch.bool))
    with pytest.raises(TunerError, match="fused confidence"):
        local_loss(torch.zeros(2, 2, 3), torch.zeros(2, 2, 3), torch.ones(3, 2))
