"""Training losses of the demo network (pure functions on batched tensors).

- :func:`regression_loss`: DUSt3R's confidence-aware, scale-normalised pointmap regression over both views
  (view 1 in camera 1, view 2 in camera 1), plus a small log-scale term that keeps predictions near metric.
- :func:`descriptor_loss`: MASt3R's InfoNCE matching loss over ground-truth correspondences (each sampled pixel
  competes against a window of pixels around its true match and the other samples' matches), plus the official
  descriptor-confidence loss (:func:`official_q_loss`: naver/mast3r's ``ConfMatchingLoss(alpha=10,
  confmode='mean')``), which drives ``Q = exp(x)`` towards ``alpha / CE`` (high for distinctive pixels, low for
  ambiguous ones; MASt3R-SLAM's tracker keeps ``sqrt(Q1 Q2) > 1.5``).
"""

from __future__ import annotations

import torch
from torch import Tensor


def _mean_dist(pts: Tensor, mask: Tensor) -> Tensor:
    """``[B]`` mean point distance over the pixels of ``mask`` (``pts [B, N, 3]``, ``mask [B, N]``)."""
    d = pts.norm(dim=-1) * mask
    return d.sum(1) / mask.sum(1).clamp(min=1)


def regression_loss(pred1: Tensor, pred2: Tensor, conf1: Tensor, conf2: Tensor, gt1: Tensor, gt2: Tensor, *,
                    valid1: Tensor | None = None, valid2: Tensor | None = None, alpha: float = 0.2,
                    scale_weight: float = 0.1) -> tuple[Tensor, dict[str, Tensor]]:
    """Confidence-aware regression of both pointmaps.

    Args:
        pred1, pred2: ``[B, H, W, 3]`` predicted view-1 and view-2 points, both in camera 1.
        conf1, conf2: ``[B, H, W]`` confidences ``>= 1``.
        gt1, gt2: ``[B, H, W, 3]`` ground truth in camera 1, metres.
        valid1, valid2: ``[B, H, W]`` bool masks of pixels with ground truth (default: all).
        alpha: weight of the ``-log C`` term (DUSt3R: 0.2).
        scale_weight: weight of ``|log s_pred - log s_gt|`` (mean point distances over both views).

    Each side is divided by its own mean distance over both views' valid pixels; the per-pixel error is the
    Euclidean distance of the normalised points. Returns the loss and detached metrics: ``regr`` (mean normalised
    error), ``conf`` (mean confidence), ``scale`` (mean |log scale ratio|).
    """
    b = pred1.shape[0]
    p = torch.cat((pred1.reshape(b, -1, 3), pred2.reshape(b, -1, 3)), dim=1)
    g = torch.cat((gt1.reshape(b, -1, 3), gt2.reshape(b, -1, 3)), dim=1)
    c = torch.cat((conf1.reshape(b, -1), conf2.reshape(b, -1)), dim=1)
    if valid1 is None:
        valid1 = torch.ones(pred1.shape[:-1], dtype=torch.bool, device=pred1.device)
    if valid2 is None:
        valid2 = torch.ones(pred2.shape[:-1], dtype=torch.bool, device=pred2.device)
    m = torch.cat((valid1.reshape(b, -1), valid2.reshape(b, -1)), dim=1).to(p.dtype)
    sp = _mean_dist(p, m).clamp(min=1e-6)
    sg = _mean_dist(g, m).clamp(min=1e-6)
    err = (p / sp[:, None, None] - g / sg[:, None, None]).norm(dim=-1)
    per_pixel = c * err - alpha * torch.log(c)
    denom = m.sum().clamp(min=1)
    conf_loss = (per_pixel * m).sum() / denom
    scale = (torch.log(sp) - torch.log(sg)).abs().mean()
    loss = conf_loss + scale_weight * scale
    metrics = {"regr": ((err * m).sum() / denom).detach(), "conf": ((c * m).sum() / denom).detach(),
               "scale": scale.detach()}
    return loss, metrics


def _sample_rows(valid: Tensor, k: int, gen: torch.Generator | None) -> Tensor:
    """``[B, k]`` indices of pixels drawn (with replacement where needed) among ``valid [B, N]``; -1 if none."""
    cpu_valid = valid.cpu()
    w = cpu_valid.float() + 1e-12
    idx = torch.multinomial(w, k, replacement=True, generator=gen)  # on the CPU: one generator for all devices
    ok = cpu_valid.gather(1, idx)
    return torch.where(ok, idx, torch.full_like(idx, -1)).to(valid.device)


def _gather(d: Tensor, idx: Tensor) -> Tensor:
    """``d [B, N, F]`` rows at ``idx [B, ...]`` -> ``[B, ..., F]``."""
    b, f = d.shape[0], d.shape[-1]
    flat = idx.reshape(b, -1)
    return d.gather(1, flat[..., None].expand(-1, -1, f)).view(*idx.shape, f)


def _direction_ce(src: Tensor, dst: Tensor, rows_src: Tensor, rows_dst: Tensor, *, height: int, width: int,
                  radius: int, temperature: float) -> tuple[Tensor, Tensor]:
    """Per-sample cross-entropy ``[B, K]`` and hit flags of matching ``src`` samples into ``dst``.

    Candidates of sample k: every pixel of ``dst`` within ``radius`` (Chebyshev) of its true match (the hard,
    local negatives that decide 2-px accuracy; pixels outside the image are masked) plus the true matches of all
    other samples (global negatives).
    """
    b, k = rows_src.shape
    q = _gather(src, rows_src) / temperature  # [B, K, F]
    r = torch.arange(-radius, radius + 1, device=src.device)
    dv, du = torch.meshgrid(r, r, indexing="ij")
    du, dv = du.reshape(-1), dv.reshape(-1)
    u = rows_dst % width
    v = rows_dst // width
    cu = u[..., None] + du
    cv = v[..., None] + dv
    inside = (cu >= 0) & (cu < width) & (cv >= 0) & (cv < height)
    cand = (cv.clamp(0, height - 1) * width + cu.clamp(0, width - 1))  # [B, K, C]
    local = torch.einsum("bkf,bkcf->bkc", q, _gather(dst, cand))
    local = local.masked_fill(~inside, float("-inf"))
    pos = _gather(dst, rows_dst)  # [B, K, F]
    glob = torch.einsum("bkf,bjf->bkj", q, pos)
    same = rows_dst[:, :, None] == rows_dst[:, None, :]  # the own match and duplicates are not negatives
    glob = glob.masked_fill(same, float("-inf"))
    logits = torch.cat((local, glob), dim=-1)
    centre = (du.numel() - 1) // 2
    ce = torch.logsumexp(logits, dim=-1) - local[..., centre]
    hit = logits.argmax(-1) == centre
    return ce, hit


def official_q_loss(ce: Tensor, q1: Tensor, q2: Tensor, *, alpha: float = 10.0,
                    weight: Tensor | None = None) -> Tensor:
    """MASt3R's confidence-weighted matching loss, as a loss on the descriptor confidences only.

    Args:
        ce: ``[...]`` per-correspondence InfoNCE cross-entropy (detached here: this loss never moves the
            descriptors).
        q1, q2: ``[...]`` descriptor confidences ``Q > 0`` of the two pixels of each correspondence.
        alpha: weight of the ``-log Q`` term (official: 10).
        weight: optional ``[...]`` 0/1 mask of the correspondences that count.

    The official criterion ``ConfMatchingLoss(confmode='mean')`` is ``mean(CE * Q - alpha * log Q)`` with ``Q``
    the mean of the two views' confidences; per correspondence it is minimal at ``Q = alpha / CE``.
    """
    q = 0.5 * (q1 + q2)
    per = ce.detach() * q - alpha * torch.log(q)
    if weight is None:
        return per.mean()
    return (per * weight).sum() / weight.sum().clamp(min=1)


def descriptor_loss(desc1: Tensor, desc2: Tensor, qconf1: Tensor, qconf2: Tensor, corr: Tensor, *,
                    n_samples: int = 256, temperature: float = 0.07, radius: int = 4, q_weight: float = 1.0,
                    q_alpha: float = 10.0, gen: torch.Generator | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """InfoNCE over ground-truth correspondences, both directions, plus the descriptor-confidence loss.

    Args:
        desc1, desc2: ``[B, H, W, F]`` unit descriptors of view 1 and view 2.
        qconf1, qconf2: ``[B, H, W]`` descriptor confidences ``Q > 0``.
        corr: ``[B, H*W]`` view-1 linear pixel index of every view-2 pixel, ``-1`` where there is none.
        n_samples: view-2 pixels with a correspondence drawn per pair (both directions use the same pairs).
        temperature: InfoNCE temperature.
        radius: half-width of the window of local negatives around each true match (pixels).
        q_weight: weight of the descriptor-confidence term (0 trains the descriptors alone: with
            ``desc_conf_head="shared"`` the term's gradient reaches the layers the descriptors share with ``Q`` and
            can collapse untrained descriptors; a ``detached`` head cannot).
        q_alpha: ``alpha`` of :func:`official_q_loss` (official: 10).

    Negatives of a sample are the pixels of the other view within ``radius`` of its true match and the true
    matches of the other samples of the pair (see :func:`_direction_ce`). Returns the loss and detached metrics:
    ``nce`` (mean cross-entropy), ``acc`` (fraction of samples whose best candidate is the true match, both
    directions), ``qconf`` (mean Q of the sampled view-2 pixels).
    """
    b, h, w, f = desc1.shape
    d1 = desc1.reshape(b, h * w, f)
    d2 = desc2.reshape(b, h * w, f)
    q1 = qconf1.reshape(b, h * w)
    q2 = qconf2.reshape(b, h * w)
    rows2 = _sample_rows(corr >= 0, n_samples, gen)  # view-2 pixels
    ok = rows2 >= 0
    rows2 = rows2.clamp(min=0)
    rows1 = corr.gather(1, rows2).clamp(min=0)  # their view-1 pixels
    ce21, hit21 = _direction_ce(d2, d1, rows2, rows1, height=h, width=w, radius=radius, temperature=temperature)
    ce12, hit12 = _direction_ce(d1, d2, rows1, rows2, height=h, width=w, radius=radius, temperature=temperature)
    okf = ok.float()
    n = okf.sum().clamp(min=1)
    nce = ((ce21 + ce12) * okf).sum() / (2 * n)
    qa2 = q2.gather(1, rows2)
    qa1 = q1.gather(1, rows1)
    ce_pair = 0.5 * (ce21 + ce12)  # one CE per correspondence, as the official symmetric InfoNCE
    q_loss = official_q_loss(ce_pair, qa1, qa2, alpha=q_alpha, weight=okf)
    acc = (((hit21 & ok).float() + (hit12 & ok).float()).sum() / (2 * n))
    metrics = {"nce": nce.detach(), "acc": acc.detach(), "qconf": ((qa2 * okf).sum() / n).detach()}
    return nce + q_weight * q_loss, metrics


def window_ce(src: Tensor, dst: Tensor, rows_src: Tensor, rows_dst: Tensor, *, height: int, width: int,
              radius: int, dilation: int, sigma: float, temperature: float) -> Tensor:
    """Per-sample soft-target cross-entropy ``[B, K]`` over exactly the candidates the matcher's refinement
    searches at one dilation level: the ``(2 radius + 1)^2`` pixels of ``dst`` at offsets ``dilation * (i, j)``
    around the true match (``frontend.matching``), pixels outside the image masked.

    The target is a Gaussian of ``sigma`` pixels on the candidates' distance to the true match (soft targets of
    about a pixel at dilation 1; at a coarse dilation it gives the search a basin). ``src, dst [B, N, F]`` unit
    descriptors, ``rows_src, rows_dst [B, K]`` linear pixel indices of the correspondences.
    """
    q = _gather(src, rows_src) / temperature  # [B, K, F]
    r = torch.arange(-radius, radius + 1, device=src.device) * dilation
    dv, du = torch.meshgrid(r, r, indexing="ij")
    du, dv = du.reshape(-1), dv.reshape(-1)
    u, v = rows_dst % width, rows_dst // width
    cu, cv = u[..., None] + du, v[..., None] + dv
    inside = (cu >= 0) & (cu < width) & (cv >= 0) & (cv < height)
    cand = cv.clamp(0, height - 1) * width + cu.clamp(0, width - 1)
    logits = torch.einsum("bkf,bkcf->bkc", q, _gather(dst, cand)).masked_fill(~inside, float("-inf"))
    d2 = (du.square() + dv.square()).to(src.dtype)
    target = torch.softmax((-d2 / (2 * sigma * sigma)).expand_as(logits).masked_fill(~inside, float("-inf")), -1)
    logp = torch.log_softmax(logits, dim=-1).masked_fill(~inside, 0.0)
    return -(target * logp).sum(-1)


def matcher_descriptor_loss(desc1: Tensor, desc2: Tensor, qconf1: Tensor, qconf2: Tensor, corr: Tensor, *,
                            radius: int, dilation_max: int, n_samples: int = 256, q_samples: int = 1024,
                            temperature: float = 0.05, sigma: float = 0.5, coarse_weight: float = 0.5,
                            q_weight: float = 1.0, q_alpha: float = 10.0,
                            gen: torch.Generator | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """The descriptor fine-tuning loss of the demo network: training that matches use.

    - ``fine``: :func:`window_ce` at dilation 1 with soft targets of ``sigma`` pixels (what decides the final
      match of the refinement), both directions;
    - ``coarse``: the same at ``dilation_max`` with ``sigma * dilation_max`` (the first refinement level: a basin
      around the true match), weighted by ``coarse_weight``;
    - ``q``: :func:`official_q_loss` (alpha ``q_alpha``) on the official InfoNCE at temperature ``temperature``
      over ``q_samples`` correspondences per pair (each against every other one, MASt3R's 'proper' mode, plus
      the local window), so that ``Q`` keeps the meaning MASt3R-SLAM's gate ``sqrt(Q1 Q2) > 1.5`` assumes.

    ``desc1, desc2 [B, H, W, F]`` unit descriptors, ``qconf1, qconf2 [B, H, W]``, ``corr [B, H*W]`` (view-1
    pixel of every view-2 pixel, -1 none). Returns the loss and detached metrics ``fine``, ``coarse``, ``nce``
    (the official CE), ``qconf`` (mean Q of the sampled pixels), ``acc`` (top-1 of the dilation-1 window).
    """
    b, h, w, f = desc1.shape
    d1, d2 = desc1.reshape(b, h * w, f), desc2.reshape(b, h * w, f)
    rows2 = _sample_rows(corr >= 0, n_samples, gen)
    ok = (rows2 >= 0).float()
    rows2 = rows2.clamp(min=0)
    rows1 = corr.gather(1, rows2).clamp(min=0)
    n = ok.sum().clamp(min=1)

    def both(dil: int, sig: float) -> Tensor:
        a = window_ce(d2, d1, rows2, rows1, height=h, width=w, radius=radius, dilation=dil, sigma=sig,
                      temperature=temperature)
        c = window_ce(d1, d2, rows1, rows2, height=h, width=w, radius=radius, dilation=dil, sigma=sig,
                      temperature=temperature)
        return ((a + c) * ok).sum() / (2 * n)

    fine = both(1, sigma)
    coarse = both(dilation_max, sigma * dilation_max) if dilation_max > 1 and coarse_weight > 0 else fine * 0
    qrows2 = _sample_rows(corr >= 0, q_samples, gen)
    qok = (qrows2 >= 0).float()
    qrows2 = qrows2.clamp(min=0)
    qrows1 = corr.gather(1, qrows2).clamp(min=0)
    with torch.no_grad():
        ce21, hit = _direction_ce(d2, d1, qrows2, qrows1, height=h, width=w, radius=radius, temperature=temperature)
        ce12, _ = _direction_ce(d1, d2, qrows1, qrows2, height=h, width=w, radius=radius, temperature=temperature)
        ce = 0.5 * (ce21 + ce12)
    q1 = qconf1.reshape(b, h * w).gather(1, qrows1)
    q2 = qconf2.reshape(b, h * w).gather(1, qrows2)
    q_loss = official_q_loss(ce, q1, q2, alpha=q_alpha, weight=qok)
    qn = qok.sum().clamp(min=1)
    metrics = {"fine": fine.detach(), "coarse": coarse.detach(), "nce": ((ce * qok).sum() / qn).detach(),
               "qconf": ((0.5 * (q1 + q2) * qok).sum() / qn).detach(),
               "acc": ((hit.float() * qok).sum() / qn).detach()}
    return fine + coarse_weight * coarse + q_weight * q_loss, metrics
