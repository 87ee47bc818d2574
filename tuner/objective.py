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
* holds (not in the paper, ``TuningConfig.hold_weight`` / ``scale_hold_weight``): both views of the pair
  (K^(l-1), K^l) decoded in full, their descriptors and confidences (feature hold) and their mean distance (scale
  hold) against the same pair under the starting prompt (:func:`hold_reference`, computed once per pair without
  gradient); added to the total with their weights.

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
from tuner.losses import feature_hold_loss, global_loss, local_loss, median_scale, scale_hold_loss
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
    hold: Tensor | None = None
    """Feature hold (unweighted), None when off or not formed."""
    scale: Tensor | None = None
    """Scale hold (unweighted), None when off or not formed."""

    def floats(self) -> dict[str, float | None]:
        """Plain floats ``{"total", "local", "global", "hold", "scale"}`` (None for a term left out)."""
        def f(t: Tensor | None) -> float | None:
            return None if t is None else float(t.detach())
        return {"total": f(self.total), "local": f(self.local), "global": f(self.global_), "hold": f(self.hold),
                "scale": f(self.scale)}


def has_local(sample: Sample) -> bool:
    """True when the sample can form the local term (predecessor with a fused pointmap)."""
    return sample.prev is not None and sample.prev.pts is not None


def has_hold(sample: Sample) -> bool:
    """True when the sample has the pair (K^(l-1), K^l) that the feature and scale holds use."""
    return sample.prev is not None


def uses_hold(config: TuningConfig) -> bool:
    """True when the config weighs the feature hold or the scale hold."""
    return config.hold_weight > 0.0 or config.scale_hold_weight > 0.0


def tracked_outputs(view1: object, view2: object) -> dict[str, Tensor]:
    """Both views of one decoded pair, stacked ``[2, ...]``: ``pts`` ``[2, H, W, 3]`` (both in view 1's frame),
    ``log_conf`` ``[2, H, W]`` and, when the network gives them, ``desc`` ``[2, H, W, F]`` and ``log_desc_conf``
    ``[2, H, W]``: what the tracker matches and weighs with (batch element 0 of each view)."""
    out = {"pts": torch.stack([view1.pts3d[0], view2.pts3d[0]]),  # type: ignore[attr-defined]
           "log_conf": torch.stack([view1.conf[0], view2.conf[0]]).clamp_min(1e-12).log()}  # type: ignore[attr-defined]
    if hasattr(view1, "desc") and hasattr(view1, "desc_conf"):
        out["desc"] = torch.stack([view1.desc[0], view2.desc[0]])  # type: ignore[attr-defined]
        out["log_desc_conf"] = torch.stack([view1.desc_conf[0],  # type: ignore[attr-defined]
                                            view2.desc_conf[0]]).clamp_min(1e-12).log()  # type: ignore[attr-defined]
    return out


def hold_reference(net: PromptableNet, prompt: Tensor, prev: KeyframeData, cur: KeyframeData) -> dict[str, Tensor]:
    """:func:`tracked_outputs` of the pair (``prev``, ``cur``) under ``prompt`` (the starting prompt), without
    gradient: the reference of the feature and scale holds (plain tensors, usable in a later graph)."""
    with torch.no_grad():
        imgs = torch.stack([prev.image, cur.image]).to(device=prompt.device, dtype=prompt.dtype)
        feats = net.encode(imgs, prompt=prompt.detach())
        if hasattr(feats, "select"):
            v1, v2 = net.decode(feats.select(slice(0, 1)), feats.select(slice(1, 2)))
        else:
            v1, v2 = net.decode(net.encode(imgs[:1], prompt=prompt.detach()),
                                net.encode(imgs[1:], prompt=prompt.detach()))
        out = tracked_outputs(v1, v2)
    return {k: v.clone() for k, v in out.items()}  # clone outside inference mode: not inference tensors


def has_global(sample: Sample) -> bool:
    """True when the sample can form the global term (two distinct earlier keyframes)."""
    return sample.h1 is not None and sample.h2 is not None and sample.h1.kf_id != sample.h2.kf_id


def consistency_losses(net: PromptableNet, prompt: Tensor, sample: Sample, *, config: TuningConfig,
                       use_local: bool | None = None, use_global: bool | None = None,
                       reference: dict[str, Tensor] | None = None) -> LossTerms:
    """Evaluate the objective for ``sample`` with ``prompt`` ``[L, N, D]``.

    ``use_local`` / ``use_global`` default to the config's mode and the sample's availability; pass True to force
    a term (it must then be available) or False to skip it. ``total`` always uses the mode's weights, so in mode
    ``off`` (weights 0) it is 0 while the forced terms are still measured.
    ``reference``: :func:`hold_reference` of the pair (``sample.prev``, ``sample.cur``) under the starting prompt;
    with it (and a hold weight > 0) the feature and scale holds enter the total. Without it they are left out.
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
    do_hold = reference is not None and uses_hold(config) and has_hold(sample)

    dtype = prompt.dtype
    pairs: list[tuple[KeyframeData, KeyframeData]] = []  # (view 1, view 2); view 1's pointmap enters the loss
    if do_local:
        assert sample.prev is not None
        pairs.append((sample.prev, sample.cur))
    if do_global:
        assert sample.h1 is not None and sample.h2 is not None
        pairs += [(sample.cur, sample.h1), (sample.cur, sample.h2)]
    full = None
    if do_hold:
        assert sample.prev is not None
        full = (sample.prev, sample.cur)
    pts, confs, held = _view1_of_pairs(net, prompt, pairs, full=full)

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
    l_hold = l_scale = None
    if do_hold:
        assert held is not None and reference is not None
        if config.hold_weight > 0.0:
            l_hold = feature_hold_loss(held, reference)
            total = total + config.hold_weight * l_hold
        if config.scale_hold_weight > 0.0:
            l_scale = scale_hold_loss(held["pts"], reference["pts"])
            total = total + config.scale_hold_weight * l_scale
    return LossTerms(total=total, local=l_local, global_=l_global, hold=l_hold, scale=l_scale)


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


def _view1_of_pairs(net: PromptableNet, prompt: Tensor, pairs: list[tuple[KeyframeData, KeyframeData]], *,
                    full: tuple[KeyframeData, KeyframeData] | None = None,
                    ) -> tuple[list[Tensor], list[Tensor], dict[str, Tensor] | None]:
    """View 1's pointmap ``[H, W, 3]`` and confidence ``[H, W]`` for each pair, with every distinct image encoded
    once. With the model's ``Features`` (``select`` / ``stack``) all images go through the encoder as one batch and
    all pairs through the decoder as one batch; ``pointmap1`` skips head 2 and the descriptor MLP, which the losses
    do not use. Other networks take the plain ``encode`` / ``decode`` path.
    ``full``: one more pair decoded with both heads, returned as :func:`tracked_outputs` (else None); when it is
    also ``pairs[0]`` that pair's view 1 is taken from this decode."""
    order: dict[int, KeyframeData] = {}
    for a, b in pairs + ([full] if full is not None else []):
        order.setdefault(a.kf_id, a)
        order.setdefault(b.kf_id, b)
    ids = list(order)
    imgs = torch.stack([order[i].image for i in ids]).to(device=prompt.device, dtype=prompt.dtype)
    batched = net.encode(imgs, prompt=prompt)
    if hasattr(batched, "select") and hasattr(type(batched), "stack"):
        feats = {i: batched.select(j) for j, i in enumerate(ids)}
        held = None
        first: list[Tensor] = []
        rest = pairs
        if full is not None:
            v1, v2 = net.decode(feats[full[0].kf_id], feats[full[1].kf_id])
            held = tracked_outputs(v1, v2)
            if pairs and (pairs[0][0].kf_id, pairs[0][1].kf_id) == (full[0].kf_id, full[1].kf_id):
                first, rest = [v1.pts3d[0], v1.conf[0]], pairs[1:]
        out_p, out_c = ([first[0]], [first[1]]) if first else ([], [])
        if rest:
            f1 = type(batched).stack([feats[a.kf_id] for a, _ in rest])
            f2 = type(batched).stack([feats[b.kf_id] for _, b in rest])
            if hasattr(net, "pointmap1"):
                pts, conf = net.pointmap1(f1, f2)  # type: ignore[attr-defined]
            else:
                v, _ = net.decode(f1, f2)
                pts, conf = v.pts3d, v.conf
            out_p += list(pts.unbind(0))
            out_c += list(conf.unbind(0))
        return out_p, out_c, held
    single = {i: net.encode(order[i].image.to(device=prompt.device, dtype=prompt.dtype).unsqueeze(0),
                            prompt=prompt) for i in ids}
    out_p, out_c = [], []
    for a, b in pairs:
        v, _ = net.decode(single[a.kf_id], single[b.kf_id])
        out_p.append(v.pts3d[0])
        out_c.append(v.conf[0])
    held = None
    if full is not None:
        held = tracked_outputs(*net.decode(single[full[0].kf_id], single[full[1].kf_id]))
    return out_p, out_c, held
