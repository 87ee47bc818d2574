"""One evaluation of the tuning objective: the forward passes of Algorithm 1 for one new keyframe, with a prompt.

For a new keyframe K^l, its predecessor K^(l-1) (whose fused pointmap is now complete) and two distinct earlier
keyframes K^h1, K^h2:

* local:  view 1 of ``decode(enc(K^(l-1)), enc(K^l))`` against the fused pointmap of K^(l-1)      (Eq. 4)
* global: view 1 of ``decode(enc(K^l), enc(K^h1))`` against view 1 of ``decode(enc(K^l), enc(K^h2))`` (Eq. 5)
* with ``tuning.target ground_truth`` (diagnostic upper bound, ``TuningConfig.target``): the local prediction
  against K^(l-1)'s true pointmap and each global prediction against K^l's true pointmap (``KeyframeData.gt_pts``,
  brought to the fused map's scale by :func:`truth_target`), the same L1 and the same weights;
* total:  ``w_local·L_local + w_global·L_global`` with the mode's weights (``TuningConfig.weights``); a term that
  cannot be formed (no fused pointmap yet, fewer than two earlier keyframes) is left out.

Every image is encoded once per evaluation with the same prompt (the prompt conditions both views of each pair), so
the gradient reaches the prompt through all encoders on the path. With the model package's network, the (up to
four) images are encoded as one batch and the (up to three) pairs decoded as one batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from geometry.camera import Intrinsics, depth_to_points
from tuner.config import TunerError, TuningConfig
from tuner.losses import global_loss, local_loss, median_scale
from tuner.net import PromptableNet

NO_TRUTH = ("tuning.target ground_truth needs a sequence with ground-truth depth and intrinsics (a synthetic suite "
            "sequence or the demo); this run's keyframes have none. Use the default tuning.target fused")
"""The refusal of a ground-truth target without depth (the app says it before the run starts, exit 2)."""


@dataclass(frozen=True, eq=False)
class KeyframeData:
    """What the tuner keeps of one keyframe.

    ``image`` ``[3, H, W]`` float in [-1, 1] (network input); ``pts`` the fused pointmap ``[H, W, 3]`` in the
    keyframe's own camera frame (network units) or None while not fused; ``conf`` the fused confidence ``[H, W]``
    or None; ``gt_pts`` the exact pointmap ``[H, W, 3]`` in the same frame, metres, NaN where the ground-truth depth
    is invalid (:func:`true_pointmap`; only for ``tuning.target ground_truth``), or None.
    """

    kf_id: int
    image: Tensor
    pts: Tensor | None = None
    conf: Tensor | None = None
    gt_pts: Tensor | None = None

    def __post_init__(self) -> None:
        if self.image.ndim != 3 or self.image.shape[0] != 3:
            raise TunerError(f"keyframe {self.kf_id}: image must be [3, H, W] in [-1, 1], got "
                             f"{tuple(self.image.shape)}")
        hw = tuple(self.image.shape[1:])
        if self.pts is not None and tuple(self.pts.shape) != (*hw, 3):
            raise TunerError(f"keyframe {self.kf_id}: fused pointmap must be [H, W, 3] = {(*hw, 3)}, got "
                             f"{tuple(self.pts.shape)}")
        if self.conf is not None and tuple(self.conf.shape) != hw:
            raise TunerError(f"keyframe {self.kf_id}: fused confidence must be [H, W] = {hw}, got "
                             f"{tuple(self.conf.shape)}")
        if self.gt_pts is not None and tuple(self.gt_pts.shape) != (*hw, 3):
            raise TunerError(f"keyframe {self.kf_id}: true pointmap must be [H, W, 3] = {(*hw, 3)}, got "
                             f"{tuple(self.gt_pts.shape)}")


def true_pointmap(depth: Tensor, intrinsics: tuple[float, float, float, float] | list[float]) -> Tensor:
    """The exact pointmap ``[H, W, 3]`` (metres, the keyframe's camera frame, OpenCV axes) of ground-truth depth
    ``[H, W]`` (metres along z, 0 = invalid) with pinhole ``intrinsics`` ``[fx, fy, cx, cy]`` at that resolution:
    ``X(u, v) = d·((u-cx)/fx, (v-cy)/fy, 1)``; pixels without valid depth are NaN (masked by the losses)."""
    if depth.ndim != 2:
        raise TunerError(f"true_pointmap: depth must be [H, W], got {tuple(depth.shape)}")
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise TunerError(f"true_pointmap: needs finite intrinsics with fx, fy > 0, got {[fx, fy, cx, cy]}; "
                         + NO_TRUTH)
    h, w = depth.shape
    d = depth.to(torch.float64)
    pts = depth_to_points(d, Intrinsics(fx, fy, cx, cy, int(w), int(h)))
    bad = ~(torch.isfinite(d) & (d > 0))
    return torch.where(bad.unsqueeze(-1), torch.full((), float("nan"), dtype=pts.dtype), pts).to(depth.dtype)


def truth_target(gt_pts: Tensor, ref: Tensor) -> Tensor:
    """``gt_pts`` ``[..., H, W, 3]`` (metres) times the detached median ratio ``‖ref‖ / ‖gt_pts‖`` over the pixels
    where both are finite: the exact shape in the units of ``ref`` (the keyframe's fused map, network units), as
    ``TuningConfig.target`` states. Detached."""
    ref = ref.detach().to(gt_pts.dtype)
    both = torch.isfinite(gt_pts).all(dim=-1) & torch.isfinite(ref).all(dim=-1)
    return (gt_pts * median_scale(ref, torch.nan_to_num(gt_pts), both)).detach()


@dataclass(frozen=True, eq=False)
class Sample:
    """The keyframes one evaluation uses: ``cur`` = K^l; ``prev`` = K^(l-1) (None: no local term);
    ``h1``, ``h2`` = the two earlier keyframes of the global term (both None: no global term)."""

    cur: KeyframeData
    prev: KeyframeData | None = None
    h1: KeyframeData | None = None
    h2: KeyframeData | None = None


@dataclass(frozen=True, eq=False)
class LossTerms:
    """Result of one evaluation: scalar tensors (attached to the prompt's graph when it requires grad)."""

    total: Tensor
    local: Tensor | None
    global_: Tensor | None

    def floats(self) -> dict[str, float | None]:
        """Plain floats ``{"total", "local", "global"}`` (None for a term left out)."""
        return {"total": float(self.total.detach()),
                "local": None if self.local is None else float(self.local.detach()),
                "global": None if self.global_ is None else float(self.global_.detach())}


def has_local(sample: Sample) -> bool:
    """True when the sample can form the local term (predecessor with a fused pointmap)."""
    return sample.prev is not None and sample.prev.pts is not None


def has_global(sample: Sample) -> bool:
    """True when the sample can form the global term (two distinct earlier keyframes)."""
    return sample.h1 is not None and sample.h2 is not None and sample.h1.kf_id != sample.h2.kf_id


def consistency_losses(net: PromptableNet, prompt: Tensor, sample: Sample, *, config: TuningConfig,
                       use_local: bool | None = None, use_global: bool | None = None) -> LossTerms:
    """Evaluate the objective for ``sample`` with ``prompt`` ``[L, N, D]``.

    ``use_local`` / ``use_global`` default to the config's mode and the sample's availability; pass True to force
    a term (it must then be available) or False to skip it. ``total`` always uses the mode's weights, so in mode
    ``off`` (weights 0) it is 0 while the forced terms are still measured.
    """
    want_local = config.uses_local if use_local is None else use_local
    want_global = config.uses_global if use_global is None else use_global
    do_local = want_local and has_local(sample)
    do_global = want_global and has_global(sample)
    if use_local and not has_local(sample):
        raise TunerError("local loss requested but the previous keyframe has no fused pointmap")
    if use_global and not has_global(sample):
        raise TunerError("global loss requested but two distinct earlier keyframes were not given")
    if not (do_local or do_global):
        raise TunerError("nothing to evaluate: neither the local nor the global term is available for this sample")

    dtype = prompt.dtype
    pairs: list[tuple[KeyframeData, KeyframeData]] = []  # (view 1, view 2); view 1's pointmap enters the loss
    if do_local:
        assert sample.prev is not None
        pairs.append((sample.prev, sample.cur))
    if do_global:
        assert sample.h1 is not None and sample.h2 is not None
        pairs += [(sample.cur, sample.h1), (sample.cur, sample.h2)]
    pts, confs = _view1_of_pairs(net, prompt, pairs)

    w_local, w_global = config.weights
    l_local = l_global = None
    total = torch.zeros((), dtype=dtype, device=prompt.device)
    k = 0
    if config.target == "ground_truth":
        return _truth_losses(sample, pts, config=config, do_local=do_local, do_global=do_global)
    if do_local:
        assert sample.prev is not None and sample.prev.pts is not None
        fused = sample.prev.pts.to(device=prompt.device, dtype=dtype)
        conf = None if sample.prev.conf is None else sample.prev.conf.to(device=prompt.device, dtype=dtype)
        l_local = local_loss(pts[0], fused, conf, min_conf=config.local_min_conf, reduction=config.reduction,
                             align_scale=config.align_scale)
        total = total + w_local * l_local
        k = 1
    if do_global:
        l_global = global_loss(pts[k], pts[k + 1], conf_h1=confs[k], conf_h2=confs[k + 1],
                               conf_weighted=config.global_conf_weighted, reduction=config.reduction,
                               scale_invariant=config.global_scale_invariant)
        total = total + w_global * l_global
    return LossTerms(total=total, local=l_local, global_=l_global)


def _truth_losses(sample: Sample, pts: list[Tensor], *, config: TuningConfig, do_local: bool,
                  do_global: bool) -> LossTerms:
    """The objective with ``tuning.target ground_truth``: view 1's predictions ``pts`` (local first, then the two
    global ones) against the true pointmaps of K^(l-1) and K^l (:func:`truth_target`; the module docstring)."""
    ref = pts[0]
    w_local, w_global = config.weights
    l_local = l_global = None
    total = torch.zeros((), dtype=ref.dtype, device=ref.device)

    def target(kf: KeyframeData, fallback: Tensor) -> Tensor:
        if kf.gt_pts is None:
            raise TunerError(f"keyframe {kf.kf_id}: no true pointmap; " + NO_TRUTH)
        gt = kf.gt_pts.to(device=ref.device, dtype=ref.dtype)
        return truth_target(gt, fallback if kf.pts is None else kf.pts.to(device=ref.device, dtype=ref.dtype))

    k = 0
    if do_local:
        assert sample.prev is not None
        l_local = local_loss(pts[0], target(sample.prev, pts[0]), None, reduction=config.reduction,
                             align_scale=config.align_scale)
        total = total + w_local * l_local
        k = 1
    if do_global:
        gt = target(sample.cur, 0.5 * (pts[k] + pts[k + 1]))
        l_global = 0.5 * (local_loss(pts[k], gt, None, reduction=config.reduction)
                          + local_loss(pts[k + 1], gt, None, reduction=config.reduction))
        total = total + w_global * l_global
    return LossTerms(total=total, local=l_local, global_=l_global)


def _view1_of_pairs(net: PromptableNet, prompt: Tensor,
                    pairs: list[tuple[KeyframeData, KeyframeData]]) -> tuple[list[Tensor], list[Tensor]]:
    """View 1's pointmap ``[H, W, 3]`` and confidence ``[H, W]`` for each pair, with every distinct image encoded
    once. With the model's ``Features`` (``select`` / ``stack``) all images go through the encoder as one batch and
    all pairs through the decoder as one batch; ``pointmap1`` skips head 2 and the descriptor MLP, which the losses
    do not use. Other networks take the plain ``encode`` / ``decode`` path."""
    order: dict[int, KeyframeData] = {}
    for a, b in pairs:
        order.setdefault(a.kf_id, a)
        order.setdefault(b.kf_id, b)
    ids = list(order)
    imgs = torch.stack([order[i].image for i in ids]).to(device=prompt.device, dtype=prompt.dtype)
    batched = net.encode(imgs, prompt=prompt)
    if hasattr(batched, "select") and hasattr(type(batched), "stack"):
        feats = {i: batched.select(j) for j, i in enumerate(ids)}
        f1 = type(batched).stack([feats[a.kf_id] for a, _ in pairs])
        f2 = type(batched).stack([feats[b.kf_id] for _, b in pairs])
        if hasattr(net, "pointmap1"):
            pts, conf = net.pointmap1(f1, f2)  # type: ignore[attr-defined]
        else:
            v, _ = net.decode(f1, f2)
            pts, conf = v.pts3d, v.conf
        return list(pts.unbind(0)), list(conf.unbind(0))
    single = {i: net.encode(order[i].image.to(device=prompt.device, dtype=prompt.dtype).unsqueeze(0),
                            prompt=prompt) for i in ids}
    out_p, out_c = [], []
    for a, b in pairs:
        v, _ = net.decode(single[a.kf_id], single[b.kf_id])
        out_p.append(v.pts3d[0])
        out_c.append(v.conf[0])
    return out_p, out_c
