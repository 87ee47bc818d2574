"""Umeyama alignment: the similarity (or rigid) transform that best maps one point set onto another.

Given corresponding points ``src[i] -> dst[i]`` (``[..., N, 3]``, any frames ``a`` and ``b``), find ``s, R, t``
minimising ``sum_i w_i |dst_i - (s R src_i + t)|^2`` (Umeyama 1991, closed form via the SVD of the weighted
cross-covariance, with the reflection fix). The result maps ``src``'s frame into ``dst``'s frame, i.e. it is
``T_dst_src``. Pure functions on torch tensors; batched over leading dimensions.
"""

from __future__ import annotations

import torch

from geometry import sim3


def umeyama(src: torch.Tensor, dst: torch.Tensor, *, with_scale: bool = True,
            weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Best ``(R [..., 3, 3], t [..., 3], s [...])`` with ``dst ≈ s R src + t`` in the weighted least-squares sense.

    ``src``, ``dst``: ``[..., N, 3]`` corresponding points; ``weights``: optional ``[..., N]`` non-negative.
    ``with_scale=False`` fixes ``s = 1`` (SE(3) alignment). Raises ``ValueError`` for mismatched shapes, fewer than
    3 points, or a degenerate (collinear / zero-weight) configuration.
    """
    if src.shape != dst.shape or src.shape[-1] != 3 or src.dim() < 2:
        raise ValueError(f"umeyama: src and dst must both be [..., N, 3], got {tuple(src.shape)}, {tuple(dst.shape)}")
    n = src.shape[-2]
    if n < 3:
        raise ValueError(f"umeyama: need at least 3 point pairs, got {n}")
    dtype = src.dtype if src.dtype in (torch.float32, torch.float64) else torch.float64
    work = torch.float64
    x = src.to(work)
    y = dst.to(work)
    if weights is None:
        w = torch.ones(x.shape[:-1], dtype=work, device=x.device)
    else:
        if weights.shape != x.shape[:-1]:
            raise ValueError(f"umeyama: weights must be {tuple(x.shape[:-1])}, got {tuple(weights.shape)}")
        if bool((weights < 0).any()):
            raise ValueError("umeyama: weights must be non-negative")
        w = weights.to(work)
    wsum = w.sum(-1, keepdim=True)
    if bool((wsum <= 0).any()):
        raise ValueError("umeyama: all weights are zero")
    wn = (w / wsum)[..., None]  # [..., N, 1]
    mx = (wn * x).sum(-2)
    my = (wn * y).sum(-2)
    xc = x - mx[..., None, :]
    yc = y - my[..., None, :]
    var_x = (wn * xc * xc).sum((-2, -1))
    cov = (yc * wn).transpose(-1, -2) @ xc  # [..., 3, 3] = sum w (y - my)(x - mx)^T
    U, S, Vh = torch.linalg.svd(cov)
    if bool((S[..., 1] <= 1e-12 * S[..., 0].clamp_min(1e-300)).any()) or bool((var_x <= 1e-300).any()):
        raise ValueError("umeyama: degenerate point configuration (points coincide or are collinear)")
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(S.shape, dtype=work, device=x.device)
    D[..., 2] = d
    R = U @ torch.diag_embed(D) @ Vh
    s = (S * D).sum(-1) / var_x if with_scale else torch.ones_like(var_x)
    t = my - s[..., None] * (R @ mx[..., None])[..., 0]
    return R.to(dtype), t.to(dtype), s.to(dtype)


def umeyama_sim3(src: torch.Tensor, dst: torch.Tensor, *, with_scale: bool = True,
                 weights: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`umeyama` as a Sim(3) ``[..., 8]`` tensor ``[t, q_xyzw, s]`` (``T_dst_src``)."""
    R, t, s = umeyama(src, dst, with_scale=with_scale, weights=weights)
    q = sim3.rotmat_to_quat(R)
    return torch.cat([t, q, s[..., None]], dim=-1)


def alignment_residuals(src: torch.Tensor, dst: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                        s: torch.Tensor) -> torch.Tensor:
    """Per-point distances ``|dst - (s R src + t)|``, ``[..., N]``."""
    moved = s[..., None, None] * (src @ R.transpose(-1, -2)) + t[..., None, :]
    return torch.linalg.norm(dst - moved, dim=-1)
