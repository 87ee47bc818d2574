"""Where two float32 matchers may legitimately disagree: the near-tie lanes, found on a float64 run of the same
algorithm.

Two float32 implementations that sum in another order (or round a norm differently) take the same discrete decisions
except where the quantities compared differ by less than their float32 round-off. Run in float64 on the same float32
inputs, the algorithm's path records, per lane, the smallest gap of any decision it takes (best vs second-best
candidate score, a level's best vs the running best; a new cost vs the old one, a cost vs the convergence threshold).
A lane whose smallest gap is above the float32 rounding of the compared values takes every decision the same way in
both float32 runs and in float64, so it must agree exactly; only the lanes below it (the near ties) may differ.
"""

from __future__ import annotations

import torch

EPS32 = float(torch.finfo(torch.float32).eps)
HALF_MIN = 6.103515625e-05  # the refinement's starting best score (frontend.matching)
MOVE_PX = 1e-5
"""Steps shorter than this (pixels) are round-off whichever way their accept test goes."""


def refinement_gaps(D11: torch.Tensor, D21: torch.Tensor, idx: torch.Tensor, *, radius: int = 3,
                    dilation_max: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """The refinement of ``frontend.matching.refine_matches`` run in float64 on ``D11 [B, H, W, F]``,
    ``D21 [B, N, F]``, ``idx [B, N]``: returns the refined ``idx [B, N]`` and per lane the smallest score gap of any
    decision on its path ``[B, N]`` (top vs second candidate of a level, the first winner vs the start value)."""
    B, H, W, Fd = D11.shape
    table = D11.double().reshape(B, H * W, Fd)
    q = D21.double()
    offs = torch.arange(-radius, radius + 1)
    off_u = offs.repeat_interleave(offs.numel())  # u offset outer, as the matcher orders the candidates
    off_v = offs.repeat(offs.numel())
    bu, bv = idx % W, idx // W
    best = torch.full(idx.shape, HALF_MIN, dtype=torch.float64)
    gap = torch.full(idx.shape, torch.inf, dtype=torch.float64)
    moved = torch.zeros(idx.shape, dtype=torch.bool)
    for d in range(dilation_max, 0, -1):
        u = bu[..., None] + off_u * d
        v = bv[..., None] + off_v * d
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        lin = torch.where(inside, u + W * v, torch.zeros_like(u))
        cand = torch.gather(table, 1, lin.reshape(B, -1, 1).expand(-1, -1, Fd)).reshape(*lin.shape, Fd)
        score = torch.where(inside, (cand * q[:, :, None, :]).sum(-1), -torch.inf)
        top2, arg2 = score.topk(2, dim=-1)
        lmax, larg = top2[..., 0], arg2[..., 0]
        second_gap = torch.where(torch.isfinite(top2[..., 1]), lmax - top2[..., 1], torch.inf)
        # once a candidate has won, the running best is the centre's own score, which every implementation
        # recomputes the same way at the next level: only the first win's comparison with the start value can tie
        start_gap = torch.where(moved, torch.inf, (lmax - best).abs())
        gap = torch.minimum(gap, torch.minimum(second_gap, start_gap))
        better = lmax > best
        moved = moved | better
        best = torch.where(better, lmax, best)
        bu = torch.where(better, torch.gather(u, -1, larg[..., None])[..., 0], bu)
        bv = torch.where(better, torch.gather(v, -1, larg[..., None])[..., 0], bv)
    return bu + W * bv, gap


def refinement_ties(D11: torch.Tensor, D21: torch.Tensor, idx: torch.Tensor, **kw) -> tuple[torch.Tensor, torch.Tensor]:
    """(float64 refined idx, near-tie mask): lanes whose smallest decision gap is within the float32 round-off of an
    ``F``-term dot product of unit-bounded vectors (``F · eps32``, twice: either side may be off)."""
    ref64, gap = refinement_gaps(D11, D21, idx, **kw)
    scale = (D11.double().norm(dim=-1).amax() * D21.double().norm(dim=-1).amax()).item()
    return ref64, gap <= 2 * D11.shape[-1] * EPS32 * scale


def projective_gaps(rays9: torch.Tensor, targets: torch.Tensor, uv_init: torch.Tensor, *, max_iter: int = 10,
                    lambda_init: float = 1e-8, convergence_thresh: float = 1e-6
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``frontend.matching._projective_match_reference`` run in float64 on the given (float32) inputs: returns
    ``uv [B, N, 2]``, ``converged [B, N]`` and per lane the smallest gap of a decision on its path relative to the
    float32 round-off of the values compared ``[B, N]``: an accept test ``cost_new < cost`` (both costs are
    ``|r - t|²`` of unit rays, rounded to about ``eps32 · |r - t|``), the convergence test against the threshold
    and the ``det > 0`` test of the 2x2 system (relative to ``a00 · a11``)."""
    from frontend.matching import _sample  # lazy: a private helper of the matcher, read only here

    B, H, W, _ = rays9.shape
    img = rays9.double().permute(0, 3, 1, 2).contiguous()
    t = targets.double()
    uv = uv_init.double()
    lo, hi = uv.new_tensor([1.0, 1.0]), uv.new_tensor([W - 2.0, H - 2.0])

    def evaluate(p):
        s = _sample(img, p, W, H)
        n = s[..., :3].norm(dim=-1, keepdim=True)
        r = torch.where(n > 1e-12, s[..., :3] / n.clamp_min(1e-300), torch.zeros_like(s[..., :3]))
        e = r - t
        return s, e, (e * e).sum(-1)

    def rounding(c):
        return 16 * EPS32 * (c.sqrt() + EPS32)

    uv = torch.minimum(torch.maximum(uv, lo), hi)
    lam = torch.full(uv.shape[:-1], lambda_init, dtype=torch.float64)
    s, e, cost = evaluate(uv)
    conv = torch.zeros_like(cost, dtype=torch.bool)
    gap = torch.full(cost.shape, torch.inf, dtype=torch.float64)
    for _ in range(max_iter):
        gx, gy = s[..., 3:6], s[..., 6:9]
        a00 = (gx * gx).sum(-1) + lam
        a01 = (gx * gy).sum(-1)
        a11 = (gy * gy).sum(-1) + lam
        b0, b1 = -(gx * e).sum(-1), -(gy * e).sum(-1)
        det = a00 * a11 - a01 * a01
        gap = torch.minimum(gap, det.abs() / (16 * EPS32 * (a00 * a11).abs() + 1e-300))
        ok = det > 0
        det = torch.where(ok, det, torch.ones_like(det))
        du = torch.where(ok, (a11 * b0 - a01 * b1) / det, torch.zeros_like(det))
        dv = torch.where(ok, (a00 * b1 - a01 * b0) / det, torch.zeros_like(det))
        step = torch.nan_to_num(torch.stack([du, dv], dim=-1), nan=0.0, posinf=0.0, neginf=0.0)
        cand = torch.minimum(torch.maximum(uv + step, lo), hi)
        s_new, e_new, cost_new = evaluate(cand)
        moves = (cand - uv).abs().amax(-1) > MOVE_PX  # a flipped accept of a shorter step is within round-off
        gap = torch.where(moves, torch.minimum(gap, (cost_new - cost).abs() / (rounding(cost) + rounding(cost_new))),
                          gap)
        accept = cost_new < cost
        uv = torch.where(accept[..., None], cand, uv)
        s = torch.where(accept[..., None], s_new, s)
        e = torch.where(accept[..., None], e_new, e)
        cost = torch.where(accept, cost_new, cost)
        conv = cost < convergence_thresh
        lam = torch.where(accept, lam * 0.1, lam * 10.0)
    gap = torch.minimum(gap, (cost - convergence_thresh).abs() / rounding(cost))
    return uv, conv, gap


def rounding_sensitive(run, rays9: torch.Tensor, targets: torch.Tensor, uv_init: torch.Tensor, *, tol_px: float,
                       seeds: int = 4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The lanes of a projective matcher ``run(rays9, targets, uv_init) -> (uv, converged)`` whose answer depends on
    float32 rounding: ``run`` is repeated in float64 and on inputs changed by at most one float32 ulp (random signs,
    ``seeds`` draws); a lane is sensitive when any repetition moves its pixel by more than ``tol_px`` or flips its
    converged flag. Returns ``(uv, converged, sensitive [B, N])`` of the unperturbed float32 run."""
    uv, conv = run(rays9, targets, uv_init)
    reruns = [run(rays9.double(), targets.double(), uv_init.double())]
    g = torch.Generator().manual_seed(9)
    for _ in range(seeds):
        s_rays = 1 + EPS32 * torch.randint(-1, 2, rays9.shape, generator=g).to(rays9.dtype)
        s_t = 1 + EPS32 * torch.randint(-1, 2, targets.shape, generator=g).to(targets.dtype)
        reruns.append(run(rays9 * s_rays, targets * s_t, uv_init))
    sensitive = torch.zeros(conv.shape, dtype=torch.bool)
    for uv_r, conv_r in reruns:
        sensitive |= ((uv_r.double() - uv.double()).abs().amax(-1) > tol_px) | (conv_r != conv)
    return uv, conv, sensitive
