"""Held-out evaluation of a two-view network: the stage-1 and matching criteria of the demo-network issue.

Per pair (view 1, view 2; ground truth from :func:`training.pairs.pair_geometry`):

- **Pointmap error**: one scale per pair, the median over both views of ``|gt| / |pred|``; the relative error of a
  view is the per-pair median over pixels of ``|s pred - gt| / |gt|``; reported as the mean over pairs.
- **Relative rotation**: a second, swapped pass gives view 2's points in its own frame; Umeyama (Sim(3), on the
  pixel grid: pixel ``n`` of both maps) from that map to the predicted view-2-in-camera-1 map gives ``T_c1_c2``.
  Its rotation error (degrees) is compared with the "no rotation" baseline (the angle of the true rotation).
  The same fit on the ground-truth maps recovers the true rotation to numerical precision.
- **Confidence informativeness**: the mean view-1/2 relative error of the pixels above the pair's median
  confidence against the pixels below it.
- **Descriptor top-1**: the training InfoNCE's accuracy (:func:`training.losses.descriptor_loss`, fixed sampling
  seed): the fraction of sampled ground-truth correspondences whose best candidate (a 9 x 9 window around the
  true match plus the other samples' matches) is the true match, both directions. Chance is about 0.003.
- **Matching**: :func:`frontend.matching.match` on the predicted pointmaps and descriptors; the fraction of view-2
  pixels with a ground-truth correspondence whose matched view-1 pixel is within 2 px of the true one.
- **Matching decomposition** (``decompose=True``): the same fraction for (a) the network's pointmaps and
  descriptors (the matching figure), (b) the ground-truth pointmaps with the network's descriptors, (c) the
  network's pointmaps, projective matching only (no descriptor refinement) and (d) the ground-truth pointmaps,
  projective only (the matcher itself). (c) against (a) says whether the descriptor refinement helps or hurts;
  (b) against (a) how much the predicted geometry costs.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

from frontend.config import MatchingConfig, TrackingConfig
from frontend.matching import match as dense_match
from frontend.matching import match_quality
from geometry.align import umeyama
from geometry.camera import camera_rays
from training.data import AugmentConfig, make_batch
from training.losses import descriptor_loss
from training.pool import PairPool


@dataclass
class EvalResult:
    """Means over the evaluated pairs (errors are fractions, angles degrees)."""

    pairs: int
    """Number of pairs evaluated."""
    view1_err: float
    """View-1 relative pointmap error after per-pair median scale alignment."""
    view2_err: float
    """View-2 (in camera 1) relative pointmap error after the same alignment."""
    view1_inlier10: float
    """Fraction of view-1 pixels with relative error below 10 %."""
    view2_inlier10: float
    """Fraction of view-2 pixels with relative error below 10 %."""
    rot_err_mean: float
    """Mean relative-rotation error of the Umeyama fit, degrees."""
    rot_err_median: float
    """Median relative-rotation error, degrees."""
    rot_identity_mean: float
    """Mean error of assuming no rotation (the true rotation angle), degrees."""
    trans_dir_err_median: float
    """Median angle between the estimated and true translation directions, degrees."""
    err_high_conf: float
    """Mean relative error of the pixels above the pair's median confidence (both views)."""
    err_low_conf: float
    """Mean relative error of the pixels below the pair's median confidence."""
    conf_mean: float
    """Mean pointmap confidence."""
    match_within2px: float
    """Fraction of view-2 pixels with a ground-truth correspondence matched within 2 px (matcher output)."""
    match_valid_within2px: float
    """The same fraction among the matches the matcher flags valid."""
    match_valid_frac: float
    """Fraction of pixels with a ground-truth correspondence that the matcher flags valid."""
    qconf_mean: float
    """Mean descriptor confidence."""
    match_proj_within2px: float = math.nan
    """Decomposition (c): within 2 px with the network's pointmaps, projective matching only (no refinement)."""
    match_gtpts_within2px: float = math.nan
    """Decomposition (b): within 2 px with the ground-truth pointmaps and the network's descriptors."""
    match_gtpts_proj_within2px: float = math.nan
    """Decomposition (d): within 2 px with the ground-truth pointmaps, projective matching only."""
    desc_top1: float = math.nan
    """Descriptor top-1 accuracy of the InfoNCE candidates (see the module docstring)."""
    plane_view1_err: float = math.nan
    """Baseline without learning: view 1 as a constant-depth plane, same alignment and metric."""
    plane_view2_err: float = math.nan
    """Baseline: view 2 as the same plane with the identity pose."""
    match_gated_frac: float = math.nan
    """Fraction of pixels with a ground-truth correspondence whose match is valid and passes the tracker's
    match-quality gate ``sqrt(Q1 Q2) > 1.5`` (``frontend.config.TrackingConfig.Q_conf``): what tracking uses."""
    match_gated_within2px: float = math.nan
    """Precision among those gated matches: the fraction within 2 px of the truth."""
    prompt_scale: float = math.nan
    """With a prompt: mean over pairs of the per-pair median ``|X_prompt| / |X_zero prompt|`` of view 1's points,
    how much the prompt rescales the network's output (1 = not at all); NaN without a prompt."""

    def as_dict(self) -> dict[str, float]:
        """A JSON-ready dict."""
        return asdict(self)


def rotation_angle_deg(R: Tensor) -> Tensor:
    """``[...]`` rotation angle of ``R [..., 3, 3]`` in degrees."""
    tr = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


def pose_from_pointmaps(pts2_own: Tensor, pts2_in1: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sim(3) ``(R, t, s)`` mapping view 2's own-frame points onto its camera-1 points, per pair (pixel grid)."""
    b = pts2_own.shape[0]
    return umeyama(pts2_own.reshape(b, -1, 3).double(), pts2_in1.reshape(b, -1, 3).double())


def _median_scale(pred: Tensor, gt: Tensor) -> Tensor:
    """``[B]`` median of ``|gt| / |pred|`` over all pixels (``[B, N, 3]`` inputs)."""
    return (gt.norm(dim=-1) / pred.norm(dim=-1).clamp(min=1e-8)).median(dim=1).values


def within_2px(found: Tensor, corr: Tensor, *, width: int) -> Tensor:
    """``[B, N]`` bool: view-2 pixels with a ground-truth match (``corr >= 0``) whose found view-1 pixel is within
    2 px (Euclidean) of it; ``found, corr [B, N]`` linear view-1 indices on a grid ``width`` pixels wide."""
    du = (found % width - corr.clamp(min=0) % width).abs()
    dv = (found // width - corr.clamp(min=0) // width).abs()
    return (du * du + dv * dv <= 4) & (corr >= 0)


@torch.no_grad()
def evaluate_pairs(net, pool: PairPool, *, n_pairs: int | None = None, batch: int = 8, match: bool = True,
                   decompose: bool = False, device: torch.device | str = "cpu",
                   prompt: Tensor | None = None) -> EvalResult:
    """Evaluate ``net`` (a :class:`model.MASt3R`) on the first ``n_pairs`` pairs of ``pool`` (no augmentation).

    ``prompt`` ``[n_enc_layers, n_tokens, enc_dim]`` conditions every forward pass (a tuned prompt of a run; None:
    no prompt tokens); with it ``prompt_scale`` compares view 1 with that of the network's zero prompt.

    ``decompose`` (needs ``match``) also runs the matcher on the ground-truth pointmaps and reports the
    projective-only fractions (the ``match_*_within2px`` decomposition fields; NaN otherwise)."""
    if decompose and not match:
        raise ValueError("evaluate_pairs: decompose needs match=True")

    mcfg = MatchingConfig().resolved(net.config)  # the refinement the tracker runs for this network
    q_gate = TrackingConfig().Q_conf

    was_training = net.training
    net.eval()
    n = len(pool) if n_pairs is None else min(n_pairs, len(pool))
    if n <= 0:
        raise ValueError("evaluate_pairs: the pool has no pairs to evaluate")
    gen = torch.Generator().manual_seed(0)
    acc: dict[str, list[np.ndarray]] = {}

    def put(key: str, value: Tensor) -> None:
        acc.setdefault(key, []).append(value.detach().double().cpu().numpy().reshape(-1))

    w = pool.pairs.width
    for start in range(0, n, batch):
        idx = np.arange(start, min(start + batch, n))
        data = make_batch(pool.batch(idx), pool, augment=AugmentConfig(swap=False, flip=False, jitter=0.0),
                          gen=gen, device=device)
        v1, v2 = net.pair(data["img1"], data["img2"], prompt=prompt)
        s1, _ = net.pair(data["img2"], data["img1"], prompt=prompt)
        b = idx.size
        if prompt is not None:
            z1, _ = net.pair(data["img1"], data["img2"], prompt=torch.zeros_like(prompt))
            ratio = v1.pts3d.norm(dim=-1) / z1.pts3d.norm(dim=-1).clamp_min(1e-12)
            put("prompt_scale", ratio.reshape(b, -1).median(dim=1).values)
        p1, p2 = v1.pts3d.reshape(b, -1, 3).double(), v2.pts3d.reshape(b, -1, 3).double()
        g1, g2 = data["pts1"].reshape(b, -1, 3).double(), data["pts2"].reshape(b, -1, 3).double()
        s = _median_scale(torch.cat((p1, p2), 1), torch.cat((g1, g2), 1))[:, None, None]
        e1 = (s * p1 - g1).norm(dim=-1) / g1.norm(dim=-1)
        e2 = (s * p2 - g2).norm(dim=-1) / g2.norm(dim=-1)
        put("view1_err", e1.median(dim=1).values)
        put("view2_err", e2.median(dim=1).values)
        plane = camera_rays(pool.pairs.camera(), device=device).reshape(1, -1, 3).double().expand(b, -1, -1)
        sp = _median_scale(torch.cat((plane, plane), 1), torch.cat((g1, g2), 1))[:, None, None]
        put("plane_view1_err", ((sp * plane - g1).norm(dim=-1) / g1.norm(dim=-1)).median(dim=1).values)
        put("plane_view2_err", ((sp * plane - g2).norm(dim=-1) / g2.norm(dim=-1)).median(dim=1).values)
        put("view1_inlier10", (e1 < 0.1).double().mean(1))
        put("view2_inlier10", (e2 < 0.1).double().mean(1))
        R, t, _ = pose_from_pointmaps(s1.pts3d, v2.pts3d)
        Rg = data["pose"][:, :3, :3].double()
        tg = data["pose"][:, :3, 3].double()
        put("rot_err", rotation_angle_deg(R.transpose(-1, -2) @ Rg))
        put("rot_identity", rotation_angle_deg(Rg))
        cosang = (t * tg).sum(-1) / (t.norm(dim=-1) * tg.norm(dim=-1)).clamp(min=1e-12)
        put("trans_dir_err", torch.rad2deg(torch.arccos(cosang.clamp(-1, 1))))
        c = torch.cat((v1.conf.reshape(b, -1), v2.conf.reshape(b, -1)), 1).double()
        e = torch.cat((e1, e2), 1)
        hi = c > c.median(dim=1, keepdim=True).values
        lo = ~hi
        put("err_high_conf", (e * hi).sum(1) / hi.sum(1).clamp(min=1))
        put("err_low_conf", (e * lo).sum(1) / lo.sum(1).clamp(min=1))
        put("conf_mean", c.mean(1))
        _, dm = descriptor_loss(v1.desc, v2.desc, v1.desc_conf, v2.desc_conf, data["corr"].to(v1.desc.device),
                                gen=gen)
        put("desc_top1", dm["acc"].reshape(1).repeat(b))  # one value per batch, weighted by its pairs
        put("qconf_mean", torch.cat((v1.desc_conf.reshape(b, -1), v2.desc_conf.reshape(b, -1)), 1).mean(1))
        if match:
            res = dense_match(v1.pts3d.float(), v2.pts3d.float(), v1.desc.float(), v2.desc.float(), config=mcfg)
            corr = data["corr"].to(res.idx.device)
            has = corr >= 0
            good = within_2px(res.idx, corr, width=w)
            put("match_within2px", good.sum(1) / has.sum(1).clamp(min=1))
            if decompose:
                gt = dense_match(data["pts1"].float(), data["pts2"].float(), v1.desc.float(), v2.desc.float(),
                                 config=mcfg)
                for key, found in (("match_proj_within2px", res.idx_proj), ("match_gtpts_within2px", gt.idx),
                                   ("match_gtpts_proj_within2px", gt.idx_proj)):
                    put(key, within_2px(found, corr, width=w).sum(1) / has.sum(1).clamp(min=1))
            vh = res.valid & has
            put("match_valid_within2px", (good & res.valid).sum(1) / vh.sum(1).clamp(min=1))
            put("match_valid_frac", vh.sum(1) / has.sum(1).clamp(min=1))
            gq = match_quality(v1.desc_conf.float().reshape(b, -1), v2.desc_conf.float().reshape(b, -1), res.idx)
            gated = vh & (gq > q_gate)
            put("match_gated_frac", gated.sum(1) / has.sum(1).clamp(min=1))
            put("match_gated_within2px", (good & gated).sum(1) / gated.sum(1).clamp(min=1))
    net.train(was_training)
    cat = {k: np.concatenate(v) for k, v in acc.items()}

    def mean(key: str) -> float:
        return float(cat[key].mean()) if key in cat else math.nan

    tdir = cat["trans_dir_err"]
    return EvalResult(pairs=n, view1_err=mean("view1_err"), view2_err=mean("view2_err"),
                      view1_inlier10=mean("view1_inlier10"), view2_inlier10=mean("view2_inlier10"),
                      rot_err_mean=mean("rot_err"), rot_err_median=float(np.median(cat["rot_err"])),
                      rot_identity_mean=mean("rot_identity"), trans_dir_err_median=float(np.median(tdir)),
                      err_high_conf=mean("err_high_conf"), err_low_conf=mean("err_low_conf"),
                      conf_mean=mean("conf_mean"), match_within2px=mean("match_within2px"),
                      match_valid_within2px=mean("match_valid_within2px"), match_valid_frac=mean("match_valid_frac"),
                      qconf_mean=mean("qconf_mean"), desc_top1=mean("desc_top1"),
                      match_proj_within2px=mean("match_proj_within2px"),
                      match_gtpts_within2px=mean("match_gtpts_within2px"),
                      match_gtpts_proj_within2px=mean("match_gtpts_proj_within2px"),
                      plane_view1_err=mean("plane_view1_err"),
                      plane_view2_err=mean("plane_view2_err"),
                      match_gated_frac=mean("match_gated_frac"),
                      match_gated_within2px=mean("match_gated_within2px"),
                      prompt_scale=mean("prompt_scale"))
