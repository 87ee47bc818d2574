"""The self-supervised consistency losses of the paper (pure functions on tensors).

Shapes: pointmaps ``[..., H, W, 3]`` (any leading batch dims, usually none or ``[B]``), confidences and masks
``[..., H, W]``. Units are those of the pointmaps (the network's scale). Both losses are L1: the per-pixel distance
is ``‖a(z) - b(z)‖₁ = Σ_c |a_c(z) - b_c(z)|`` over the 3 coordinates, then reduced over pixels z either by a sum
(Eq. 4/5 literally) or by a mean over the valid pixels (our default, resolution-independent).

* Local (Eq. 4): ``L_local = Σ_z ‖X̃_{l-1}(z) - X^{l-1}_{l-1}(z)‖₁`` between the fused pointmap of keyframe K^(l-1)
  (pseudo ground truth, detached, in K^(l-1)'s camera frame) and the network's fresh prediction of K^(l-1) from
  the pair (K^(l-1), K^l), view 1, also in K^(l-1)'s frame.
* Global (Eq. 5): ``L_global = Σ_z ‖X^l_{h1}(z) - X^l_{h2}(z)‖₁`` between two predictions of keyframe K^l, view 1
  of the pairs (K^l, K^h1) and (K^l, K^h2), both in K^l's frame. Gradients flow into both predictions.
  Scale-invariant form (opt-in, ``TuningConfig.global_scale_invariant``):
  ``m̄ · Σ_z ‖X_{h1}(z)/m_1 - X_{h2}(z)/m_2‖₁`` with ``m_i`` the mean distance ``‖X_{hi}(z)‖₂`` over pixels and
  ``m̄ = (m_1 + m_2)/2`` detached: the same value as Eq. 5 when the two predictions share their scale, and no
  gradient along a common scale (Eq. 5 falls by shrinking both).
"""

from __future__ import annotations

import torch
from torch import Tensor

from tuner.config import Reduction, TunerError


def _check_pointmaps(a: Tensor, b: Tensor, what: str) -> None:
    if a.shape != b.shape or a.ndim < 3 or a.shape[-1] != 3:
        raise TunerError(f"{what}: expected two pointmaps of the same shape [..., H, W, 3], got "
                         f"{tuple(a.shape)} and {tuple(b.shape)}")


def masked_l1(a: Tensor, b: Tensor, *, valid: Tensor | None = None, weight: Tensor | None = None,
              reduction: Reduction = "mean") -> Tensor:
    """Reduced per-pixel L1 distance between two pointmaps.

    Args:
        a, b: pointmaps ``[..., H, W, 3]``.
        valid: optional bool mask ``[..., H, W]``; pixels where it is False contribute nothing (not even NaN: the
            difference is replaced before reduction, so non-finite values there never poison the gradient).
        weight: optional non-negative per-pixel weight ``[..., H, W]`` (treated as a constant by the caller).
        reduction: ``sum`` = Σ_z w(z)·‖a(z)-b(z)‖₁; ``mean`` = that sum divided by the number of valid pixels.

    Returns:
        A scalar tensor. With no valid pixel, 0 (still attached to the graph of ``a`` and ``b``).
    """
    _check_pointmaps(a, b, "masked_l1")
    per_pixel_shape = a.shape[:-1]
    diff = a - b
    if valid is not None:
        if valid.shape != per_pixel_shape:
            raise TunerError(f"masked_l1: mask shape {tuple(valid.shape)} does not match pointmap pixels "
                             f"{tuple(per_pixel_shape)}")
        diff = torch.where(valid.unsqueeze(-1), diff, torch.zeros((), dtype=diff.dtype, device=diff.device))
    per_pixel = diff.abs().sum(dim=-1)
    if weight is not None:
        if weight.shape != per_pixel_shape:
            raise TunerError(f"masked_l1: weight shape {tuple(weight.shape)} does not match pointmap pixels "
                             f"{tuple(per_pixel_shape)}")
        per_pixel = per_pixel * weight.to(per_pixel.dtype)
    total = per_pixel.sum()
    if reduction == "sum":
        return total
    if reduction == "mean":
        n = per_pixel.numel() if valid is None else int(valid.sum())
        return total / max(n, 1)
    raise TunerError(f"reduction must be 'mean' or 'sum', got {reduction!r}")


def local_valid_mask(fused: Tensor, fused_conf: Tensor | None, *, min_conf: float) -> Tensor:
    """Pixels of a fused pointmap ``[..., H, W, 3]`` that can serve as pseudo ground truth: finite points and, when
    ``fused_conf [..., H, W]`` is given, fused confidence > ``min_conf``. Returns bool ``[..., H, W]``."""
    valid = torch.isfinite(fused).all(dim=-1)
    if fused_conf is not None:
        if fused_conf.shape != fused.shape[:-1]:
            raise TunerError(f"fused confidence shape {tuple(fused_conf.shape)} does not match the fused pointmap "
                             f"pixels {tuple(fused.shape[:-1])}")
        valid = valid & torch.isfinite(fused_conf) & (fused_conf > min_conf)
    return valid


def median_scale(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Detached scalar s = median over valid pixels of ‖pred(z)‖₂ / ‖target(z)‖₂ (1 when nothing is usable), so that
    ``s·target`` has the scale of ``pred``."""
    with torch.no_grad():
        tn = target.norm(dim=-1)
        ok = valid & (tn > 0) & torch.isfinite(tn)
        if not bool(ok.any()):
            return torch.ones((), dtype=pred.dtype, device=pred.device)
        ratio = pred.norm(dim=-1)[ok] / tn[ok]
        return ratio.median().to(pred.dtype)


def local_loss(pred_prev: Tensor, fused_prev: Tensor, fused_conf: Tensor | None = None, *, min_conf: float = 0.0,
               reduction: Reduction = "mean", align_scale: bool = False) -> Tensor:
    """Local consistency loss (Eq. 4).

    Args:
        pred_prev: the network's prediction of K^(l-1) from the pair (K^(l-1), K^l), view 1, ``[..., H, W, 3]`` in
            K^(l-1)'s camera frame.
        fused_prev: the fused (complete) pointmap of K^(l-1), same shape and frame; detached here (pseudo GT).
        fused_conf: its fused confidence ``[..., H, W]``, or None (all finite pixels are used).
        min_conf: pixels with fused confidence <= this are masked (``-inf``: keep all finite ones, the paper).
        reduction: see ``masked_l1``.
        align_scale: rescale the fused pointmap by ``median_scale`` first (not in the paper).
    """
    _check_pointmaps(pred_prev, fused_prev, "local_loss")
    target = fused_prev.detach().to(pred_prev.dtype)
    conf = None if fused_conf is None else fused_conf.detach()
    valid = local_valid_mask(target, conf, min_conf=min_conf)
    if align_scale:
        target = target * median_scale(pred_prev.detach(), target, valid)
    return masked_l1(pred_prev, target, valid=valid, reduction=reduction)


def mean_distance(pts: Tensor) -> Tensor:
    """Mean over pixels of ``‖pts(z)‖₂`` for pointmaps ``[..., H, W, 3]``: ``[...]`` (attached to the graph)."""
    return pts.norm(dim=-1).flatten(-2).mean(dim=-1)


def global_loss(pred_h1: Tensor, pred_h2: Tensor, *, conf_h1: Tensor | None = None, conf_h2: Tensor | None = None,
                conf_weighted: bool = False, reduction: Reduction = "mean", scale_invariant: bool = False) -> Tensor:
    """Global consistency loss (Eq. 5) between two predictions of keyframe K^l, ``[..., H, W, 3]`` in K^l's frame,
    from the pairs (K^l, K^h1) and (K^l, K^h2).

    With ``conf_weighted`` each pixel is weighted by min(conf_h1, conf_h2) normalised to mean 1 (detached; both
    confidences ``[..., H, W]`` are then required). Without it all pixels weigh the same (the paper).
    With ``scale_invariant`` each prediction is divided by its own :func:`mean_distance` and the L1 multiplied by
    their detached mean (module docstring); False is Eq. 5 literally.
    """
    _check_pointmaps(pred_h1, pred_h2, "global_loss")
    if scale_invariant:
        m1, m2 = mean_distance(pred_h1), mean_distance(pred_h2)
        tiny = torch.finfo(pred_h1.dtype).tiny
        m_bar = (0.5 * (m1 + m2)).detach()[..., None, None, None]
        pred_h1 = pred_h1 / m1.clamp_min(tiny)[..., None, None, None] * m_bar
        pred_h2 = pred_h2 / m2.clamp_min(tiny)[..., None, None, None] * m_bar
    weight = None
    if conf_weighted:
        if conf_h1 is None or conf_h2 is None:
            raise TunerError("global_loss: conf_weighted=True needs both predicted confidences conf_h1 and conf_h2")
        w = torch.minimum(conf_h1.detach(), conf_h2.detach())
        weight = w / w.mean().clamp_min(torch.finfo(w.dtype).tiny)
    return masked_l1(pred_h1, pred_h2, weight=weight, reduction=reduction)


def feature_hold_loss(outputs: dict[str, Tensor], reference: dict[str, Tensor]) -> Tensor:
    """Feature hold (not in the paper): how far the outputs the tracker matches with moved from a reference.

    ``outputs`` and ``reference`` map names to tensors of equal shapes: ``desc`` ``[..., H, W, F]`` descriptors,
    ``log_conf`` and ``log_desc_conf`` ``[..., H, W]`` log confidences (any other key, e.g. ``pts``, is ignored).
    Returns the mean over pixels of ``Σ_c (desc_c - ref_c)² + (log_conf - ref)² + (log_desc_conf - ref)²`` over the
    keys both hold; the reference is detached. Squared, so the gradient is zero where nothing moved.
    """
    total: Tensor | None = None
    for key in ("desc", "log_conf", "log_desc_conf"):
        if key not in outputs or key not in reference:
            continue
        a, b = outputs[key], reference[key].detach().to(outputs[key].dtype)
        if a.shape != b.shape:
            raise TunerError(f"feature_hold_loss: {key} shapes differ: {tuple(a.shape)} and {tuple(b.shape)}")
        sq = (a - b).square()
        per_pixel = sq.sum(dim=-1) if key == "desc" else sq
        total = per_pixel.mean() if total is None else total + per_pixel.mean()
    if total is None:
        raise TunerError("feature_hold_loss: no descriptor or confidence to hold (keys desc, log_conf, "
                         "log_desc_conf)")
    return total


def scale_hold_loss(pts: Tensor, ref_pts: Tensor) -> Tensor:
    """Scale hold (not in the paper): ``(log m - log m0)²`` averaged over the leading dims, ``m`` the
    :func:`mean_distance` of pointmaps ``pts [..., H, W, 3]`` and ``m0`` that of ``ref_pts`` (detached)."""
    _check_pointmaps(pts, ref_pts, "scale_hold_loss")
    tiny = torch.finfo(pts.dtype).tiny
    m = mean_distance(pts).clamp_min(tiny)
    m0 = mean_distance(ref_pts.detach().to(pts.dtype)).clamp_min(tiny)
    return (m.log() - m0.log()).square().mean()
