"""Dense matching between two pointmaps of one decode (mast3r_slam.md §5), vectorised over all pixels.

Inputs come from one two-view prediction: view 1 is the *reference* image, ``X11 [B, H, W, 3]`` its own points in
its own camera frame, ``X21 [B, H, W, 3]`` view 2's points in view 1's frame; ``D11``/``D21 [B, H, W, F]`` the
per-pixel unit descriptors. For every view-2 pixel ``n`` we find the view-1 pixel ``p(n)`` whose ray best explains
``X21[n]``; the result is ``idx [B, H*W]`` (linear view-1 index ``u + W·v`` per view-2 pixel) and ``valid [B, H*W]``.

Steps: projective matching (§5.2, a 2-D Levenberg-Marquardt per pixel, fixed iteration count), the 3-D consistency
/ occlusion test (§5.3, decided on the projective match), descriptor refinement over dilated windows (§5.4, chunked to
bound memory). No per-pixel Python and no data-dependent control flow: every pixel runs every iteration.

Speed (``bench/frontend.py``): the default eager kernels are MASt3R-SLAM's exact search; on this project's 2-core CPU
the refinement (245 candidates per pixel) is most of a frame and already at its eager floor (a gather, a multiply and a
reduction per candidate). Opt-in ``MatchingConfig`` fields trade that for speed: ``refine_compile`` /
``match_compile`` (``torch.compile``-fused kernels, :mod:`frontend.compiled`; same search up to float round-off),
``refine_precision`` (fp16/bf16 descriptor tables; no faster on this CPU) and smaller windows (``radius``,
``dilation_max``, ``max_iter``), which change the search.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from frontend.compiled import failed, padded_width, projective_step, refine_levels, resolve_backend, run_compiled
from frontend.config import MatchingConfig
from frontend.errors import FrontendError
from frontend.kernels import select
from geometry.rays import safe_normalize

__all__ = [
    "MatchResult",
    "match",
    "match_quality",
    "projective_match",
    "ray_image",
    "refine_matches",
    "warm_up",
]

_PRECISION: dict[str, torch.dtype | None] = {"full": None, "float16": torch.float16, "bfloat16": torch.bfloat16}
"""``MatchingConfig.refine_precision`` -> descriptor table dtype (None = the descriptors' own float dtype)."""

_HALF_MIN = 6.103515625e-05
"""Start value of the refinement's running best score (the smallest normal fp16): a match must score above it."""


@dataclass
class MatchResult:
    """Matches of every view-2 pixel into view 1."""

    idx: torch.Tensor
    """``[B, H*W]`` int64: linear view-1 pixel index ``u + W·v`` matched to each view-2 pixel (after refinement)."""
    valid: torch.Tensor
    """``[B, H*W]`` bool: converged projective match that passed the 3-D distance test (decided before refinement)."""
    idx_proj: torch.Tensor
    """``[B, H*W]`` int64: the projective match before descriptor refinement (what the validity test saw)."""


def _check_maps(X11: torch.Tensor, X21: torch.Tensor) -> None:
    if X11.dim() != 4 or X11.shape[-1] != 3:
        raise FrontendError(f"matching: X11 must be [B, H, W, 3], got {tuple(X11.shape)}")
    if X21.shape != X11.shape:
        raise FrontendError(f"matching: X21 {tuple(X21.shape)} must have the shape of X11 {tuple(X11.shape)}")
    if X11.shape[1] < 3 or X11.shape[2] < 3:
        raise FrontendError(f"matching: images must be at least 3x3 pixels, got {X11.shape[2]}x{X11.shape[1]}")


def ray_image(X11: torch.Tensor) -> torch.Tensor:
    """The 9-channel image ``[B, H, W, 9]`` = [unit ray | d/du | d/dv] of view 1's pointmap ``[B, H, W, 3]``.

    Gradients: 3x3 Scharr kernel ``[[-3, 0, 3], [-10, 0, 10], [-3, 0, 3]] / 32`` (cross-correlation) and its
    transpose, on the normalised ray image after 1-pixel reflect padding.
    """
    rays, _ = safe_normalize(X11)
    img = rays.permute(0, 3, 1, 2)  # [B, 3, H, W]
    k = torch.tensor([[-3.0, 0.0, 3.0], [-10.0, 0.0, 10.0], [-3.0, 0.0, 3.0]], dtype=img.dtype,
                     device=img.device) / 32.0
    weight = torch.stack([k, k.t()])[:, None].repeat(3, 1, 1, 1)  # [6, 1, 3, 3]: (gx, gy) per channel
    grads = F.conv2d(F.pad(img, (1, 1, 1, 1), mode="reflect"), weight, groups=3)  # [B, 6, H, W]
    gx, gy = grads[:, 0::2], grads[:, 1::2]
    return torch.cat([img, gx, gy], dim=1).permute(0, 2, 3, 1).contiguous()


def _sample(img_chw: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Bilinear samples ``[B, N, C]`` of ``img_chw [B, C, H, W]`` at pixel coordinates ``uv [B, N, 2]`` (in range)."""
    scale = uv.new_tensor([2.0 / (width - 1), 2.0 / (height - 1)])
    grid = (uv * scale - 1.0)[:, None]  # [B, 1, N, 2]
    out = F.grid_sample(img_chw, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, 0].transpose(1, 2)


def projective_match(rays9: torch.Tensor, targets: torch.Tensor, uv_init: torch.Tensor, *, max_iter: int = 10,
                     lambda_init: float = 1e-8, convergence_thresh: float = 1e-6,
                     compile_backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Iterative projective matching (§5.2): per target ray, the view-1 pixel whose ray is closest.

    ``rays9 [B, H, W, 9]`` from :func:`ray_image`; ``targets [B, N, 3]`` unit rays; ``uv_init [B, N, 2]`` float
    start pixels. Runs exactly ``max_iter`` LM iterations for every lane (absolute damping, x0.1 / x10 schedule,
    accept-if-better). Returns float pixels ``[B, N, 2]`` clamped to ``[1, W-2] x [1, H-2]`` and the converged flag of
    the last iteration ``[B, N]``.

    Works channel-major: the bilinear samples stay in ``grid_sample``'s ``[B, 9, N]`` layout and every per-pixel
    quantity is a contiguous ``[B, N]`` row, with the 3-vector dot products and norms written out per channel (a
    reduction over a trailing dimension of 3 on a strided tensor is what made the straightforward form slow). The
    arithmetic is that of :func:`_projective_match_reference` up to float round-off in the ray norms.
    ``compile_backend`` (e.g. ``"inductor"``) runs all iterations as one ``torch.compile``-fused loop per image
    (:func:`frontend.compiled.projective_step`, one compiled graph per iteration; the eager kernel if compilation
    fails).
    """
    B, H, W, _ = rays9.shape
    N = targets.shape[1]
    compile_backend = resolve_backend(compile_backend, rays9.device)
    if compile_backend is not None:
        out = _projective_compiled(rays9, targets, uv_init, max_iter=max_iter, lambda_init=lambda_init,
                                   convergence_thresh=convergence_thresh, backend=compile_backend)
        if out is not None:
            return out
    img = rays9.permute(0, 3, 1, 2).contiguous()
    dt = uv_init.dtype
    sx = torch.tensor(2.0 / (W - 1), dtype=dt, device=uv_init.device)
    sy = torch.tensor(2.0 / (H - 1), dtype=dt, device=uv_init.device)
    t = targets.to(dt).transpose(1, 2).contiguous()  # [B, 3, N]
    grid = torch.empty((B, 1, N, 2), dtype=dt, device=uv_init.device)

    def evaluate(u: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, 9, N]`` = [ray error e | d/du | d/dv] at ``(u, v)`` and the cost ``|e|² [B, N]``."""
        torch.mul(u, sx, out=grid[:, 0, :, 0])
        torch.mul(v, sy, out=grid[:, 0, :, 1])
        grid.sub_(1.0)
        smp = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)[:, :, 0]
        x0, x1, x2 = smp[:, 0], smp[:, 1], smp[:, 2]
        n = torch.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        ok = n > 1e-12
        okf = ok[:, None].expand(B, 3, N)
        r = select(okf, smp[:, :3] / select(ok, n, 1.0)[:, None], 0.0)
        e = smp[:, :3]
        torch.sub(r, t, out=e)
        e0, e1, e2 = e[:, 0], e[:, 1], e[:, 2]
        return smp, e0 * e0 + e1 * e1 + e2 * e2

    u = uv_init[..., 0].clamp(1.0, W - 2.0)
    v = uv_init[..., 1].clamp(1.0, H - 2.0)
    lam = torch.full((B, N), lambda_init, dtype=dt, device=uv_init.device)
    G, cost = evaluate(u, v)
    converged = torch.zeros((B, N), dtype=torch.bool, device=uv_init.device)
    for _ in range(max_iter):
        e0, e1, e2, gx0, gx1, gx2, gy0, gy1, gy2 = G.unbind(1)
        a00 = gx0 * gx0 + gx1 * gx1 + gx2 * gx2 + lam
        a01 = gx0 * gy0 + gx1 * gy1 + gx2 * gy2
        a11 = gy0 * gy0 + gy1 * gy1 + gy2 * gy2 + lam
        b0 = -(gx0 * e0 + gx1 * e1 + gx2 * e2)
        b1 = -(gy0 * e0 + gy1 * e1 + gy2 * e2)
        det = a00 * a11 - a01 * a01
        ok = det > 0
        det = select(ok, det, 1.0)
        du = select(ok, (a11 * b0 - a01 * b1) / det, 0.0).nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
        dv = select(ok, (a00 * b1 - a01 * b0) / det, 0.0).nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
        cu = du.add_(u).clamp_(1.0, W - 2.0)
        cv = dv.add_(v).clamp_(1.0, H - 2.0)
        G_new, cost_new = evaluate(cu, cv)
        accept = cost_new < cost
        u = select(accept, cu, u)
        v = select(accept, cv, v)
        G = select(accept[:, None].expand(B, 9, N), G_new, G)
        converged = (accept & (cost_new < convergence_thresh)) | (~accept & (cost < convergence_thresh))
        cost = select(accept, cost_new, cost)
        lam = select(accept, lam * 0.1, lam * 10.0)
    return torch.stack([u, v], dim=-1), converged


def _projective_compiled(rays9: torch.Tensor, targets: torch.Tensor, uv_init: torch.Tensor, *, max_iter: int,
                         lambda_init: float, convergence_thresh: float, backend: str
                         ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """:func:`projective_match` through the compiled :func:`frontend.compiled.projective_step`, one image at a time
    (None if the backend failed to compile)."""
    B, H, W, _ = rays9.shape
    dt = uv_init.dtype
    uvs, convs = [], []
    for b in range(B):
        img = rays9[b].reshape(H * W, 9).to(dt).contiguous()
        t = targets[b].to(dt).T.contiguous()
        n = t.shape[1]
        state = torch.zeros((14, n), dtype=dt, device=uv_init.device)
        state[0] = uv_init[b, :, 0].clamp(1.0, W - 2.0)
        state[1] = uv_init[b, :, 1].clamp(1.0, H - 2.0)
        state[2] = lambda_init
        for it in range(max_iter + 1):
            state = run_compiled(projective_step, backend, img, t, state, W, H, convergence_thresh, it == 0)
            if state is None:
                return None
        uvs.append(state[:2].T)
        convs.append(state[4] > 0.5)
    return torch.stack(uvs), torch.stack(convs)


def _projective_match_reference(rays9: torch.Tensor, targets: torch.Tensor, uv_init: torch.Tensor, *,
                                max_iter: int = 10, lambda_init: float = 1e-8, convergence_thresh: float = 1e-6
                                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Straightforward ``[B, N, 9]`` form of :func:`projective_match`: the reference it is tested against."""
    B, H, W, _ = rays9.shape
    img = rays9.permute(0, 3, 1, 2).contiguous()
    lo = uv_init.new_tensor([1.0, 1.0])
    hi = uv_init.new_tensor([W - 2.0, H - 2.0])

    def evaluate(uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s = _sample(img, uv, W, H)
        r, _ = safe_normalize(s[..., :3])
        e = r - targets
        return s, e, (e * e).sum(-1)

    uv = torch.minimum(torch.maximum(uv_init, lo), hi)
    lam = torch.full(uv.shape[:-1], lambda_init, dtype=uv.dtype, device=uv.device)
    s, e, cost = evaluate(uv)
    converged = torch.zeros_like(cost, dtype=torch.bool)
    for _ in range(max_iter):
        gx, gy = s[..., 3:6], s[..., 6:9]
        a00 = (gx * gx).sum(-1) + lam
        a01 = (gx * gy).sum(-1)
        a11 = (gy * gy).sum(-1) + lam
        b0 = -(gx * e).sum(-1)
        b1 = -(gy * e).sum(-1)
        det = a00 * a11 - a01 * a01
        ok = det > 0
        det = torch.where(ok, det, torch.ones_like(det))
        du = torch.where(ok, (a11 * b0 - a01 * b1) / det, torch.zeros_like(det))
        dv = torch.where(ok, (a00 * b1 - a01 * b0) / det, torch.zeros_like(det))
        step = torch.nan_to_num(torch.stack([du, dv], dim=-1), nan=0.0, posinf=0.0, neginf=0.0)
        cand = torch.minimum(torch.maximum(uv + step, lo), hi)
        s_new, e_new, cost_new = evaluate(cand)
        accept = cost_new < cost
        uv = torch.where(accept[..., None], cand, uv)
        s = torch.where(accept[..., None], s_new, s)
        e = torch.where(accept[..., None], e_new, e)
        converged = torch.where(accept, cost_new < convergence_thresh, cost < convergence_thresh)
        cost = torch.where(accept, cost_new, cost)
        lam = torch.where(accept, lam * 0.1, lam * 10.0)
    return uv, converged


def refine_matches(D11: torch.Tensor, D21: torch.Tensor, idx: torch.Tensor, *, radius: int = 3,
                   dilation_max: int = 5, chunk: int = 32768, compile_backend: str | None = None,
                   table_dtype: torch.dtype | None = None) -> torch.Tensor:
    """Descriptor refinement over dilated windows (§5.4).

    ``D11 [B, H, W, F]`` view-1 descriptors, ``D21 [B, N, F]`` view-2 descriptors, ``idx [B, N]`` int64 start matches.
    For d = dilation_max..1 the (2·radius+1)^2 candidates ``c + d·(i - radius, j - radius)`` (i along u, outer) are
    scored by the descriptor dot product; a candidate replaces the running best only if it scores strictly higher
    (the best score is never reset between levels; it starts at the smallest fp16 normal; among equal scores of one
    level the first candidate wins), and the window re-centres on the best after each level. Candidates outside the
    image are skipped. Scores are accumulated in float32 (float64 for float64 descriptors). Returns refined
    ``idx [B, N]``.

    The view-1 descriptors are copied once into a zero-padded contiguous table (a border of ``radius·dilation_max``
    pixels), so every candidate is the window centre's padded linear index plus a constant and needs no bounds test:
    a padded (outside) candidate scores exactly 0, which never beats the running best (>= the fp16 minimum > 0).

    Eager path (default): per level and candidate one row gather, one in-place multiply and one matrix-vector product
    write the score row of a ``[K, chunk]`` buffer; one max over the K rows picks the level's winner. Memory:
    ``chunk x (K + F)`` floats plus the padded table. ``compile_backend`` (e.g. ``"inductor"``) instead runs all
    levels of a chunk as one ``torch.compile``-fused gather-dot-argmax loop (:func:`frontend.compiled.refine_levels`;
    ``chunk x K`` floats; table rows padded with zero channels to whole vectors, :func:`frontend.compiled.padded_width`;
    the eager path if compilation fails). Both equal :func:`_refine_matches_reference` except
    where two candidates' scores differ only by float round-off (the dot products are summed in another order).

    ``table_dtype`` (``torch.float16`` / ``torch.bfloat16``; None = the descriptors' float dtype) stores both
    descriptor sets rounded to that precision (MASt3R-SLAM's CUDA kernel uses fp16); products and sums stay float32.
    This changes the numerics: ``bench/frontend.py --refine-dtype`` reports the agreement with the float32 path.
    """
    if radius == 0:
        return idx.clone()
    compile_backend = resolve_backend(compile_backend, D11.device)
    B, H, W, Fd = D11.shape
    N = D21.shape[1]
    dt = D11.dtype if D11.dtype in (torch.float32, torch.float64) else torch.float32
    store = dt if table_dtype is None else table_dtype
    pad = radius * dilation_max
    Hp, Wp = H + 2 * pad, W + 2 * pad
    Fp = Fd if compile_backend is None else padded_width(Fd, store, D11.device)
    table = torch.zeros((B, Hp, Wp, Fp), dtype=store, device=D11.device)
    table[:, pad:pad + H, pad:pad + W, :Fd] = D11
    table = table.reshape(B * Hp * Wp, Fp)
    k = 2 * radius + 1
    offsets = [(i - radius) + Wp * (j - radius) for i in range(k) for j in range(k)]  # i (u offset) outer
    c_all = idx.to(torch.long)
    pos_all = (c_all // W + pad) * Wp + (c_all % W + pad) + (torch.arange(B, device=idx.device) * (Hp * Wp))[:, None]
    if compile_backend is not None:
        q = D21.to(store) if Fp == Fd else F.pad(D21.to(store), (0, Fp - Fd))
        out = _refine_compiled(table, q, pos_all, offsets, dilation_max, chunk, compile_backend, dt)
        if out is not None:
            p = out - (torch.arange(B, device=idx.device) * (Hp * Wp))[:, None]
            return ((p // Wp - pad) * W + (p % Wp - pad)).to(idx.dtype)
        table = table[:, :Fd].contiguous() if Fp != Fd else table  # the eager kernel below, unpadded
    itype = torch.int32 if B * Hp * Wp < 2**31 else torch.int64
    off_t = torch.tensor(offsets, dtype=itype, device=idx.device)
    ones = torch.ones(Fd, dtype=dt, device=D11.device)
    step = min(chunk, N) if N else 1
    scores = torch.empty((k * k, step), dtype=dt, device=D11.device)
    buf = torch.empty((step, Fd), dtype=dt, device=D11.device)
    sbuf = buf if store == dt else torch.empty((step, Fd), dtype=store, device=D11.device)
    lin = torch.empty(step, dtype=itype, device=idx.device)
    out = torch.empty_like(idx)
    for b in range(B):
        for start in range(0, N, step):
            sl = slice(start, min(N, start + step))
            n = sl.stop - sl.start
            q = D21[b, sl].to(store).to(dt).contiguous()
            pos = pos_all[b, sl].to(itype)
            best = torch.full((n,), _HALF_MIN, dtype=dt, device=D11.device)
            sc, bf, ln = scores[:, :n], buf[:n], lin[:n]
            sb = bf if sbuf is buf else sbuf[:n]
            for d in range(dilation_max, 0, -1):
                for kk, off in enumerate(offsets):
                    torch.add(pos, off * d, out=ln)
                    torch.index_select(table, 0, ln, out=sb)
                    if sb is not bf:
                        bf.copy_(sb)
                    bf.mul_(q)
                    torch.mv(bf, ones, out=sc[kk])
                lmax, larg = sc.max(dim=0)
                better = lmax > best
                best = torch.where(better, lmax, best)
                pos = torch.where(better, pos + off_t[larg] * d, pos)
            p = pos.to(torch.long) - b * Hp * Wp
            out[b, sl] = (p // Wp - pad) * W + (p % Wp - pad)
    return out


def _refine_compiled(table: torch.Tensor, D21: torch.Tensor, pos_all: torch.Tensor, offsets: list[int],
                     dilation_max: int, chunk: int, backend: str, dt: torch.dtype) -> torch.Tensor | None:
    """Padded refined positions ``[B, N]`` through the compiled :func:`frontend.compiled.refine_levels`, one image
    at a time in chunks of ``min(chunk, N)`` pixels (so a batch of any size reuses the kernels of one image: at most
    two chunk shapes per image size, each compiled once)."""
    B, N, Fd = D21.shape
    offs = torch.tensor(offsets, dtype=torch.long, device=pos_all.device)
    dil = tuple(range(dilation_max, 0, -1))
    res = torch.empty_like(pos_all)
    acc = torch.float32 if dt != torch.float64 else dt
    P = table.shape[0] // B  # padded pixels per image
    for b in range(B):
        tb = table[b * P:(b + 1) * P]
        for start in range(0, N, chunk):
            sl = slice(start, min(N, start + chunk))
            best = torch.full((sl.stop - sl.start,), _HALF_MIN, dtype=acc, device=pos_all.device)
            r = run_compiled(refine_levels, backend, tb, D21[b, sl].contiguous(),
                             (pos_all[b, sl] - b * P).contiguous(), offs, best, dil)
            if r is None:
                return None
            res[b, sl] = r + b * P
    return res


def _refine_matches_reference(D11: torch.Tensor, D21: torch.Tensor, idx: torch.Tensor, *, radius: int = 3,
                              dilation_max: int = 5, chunk: int = 32768) -> torch.Tensor:
    """Straightforward refinement (gather ``[chunk, K, F]`` candidates + bmm per level): the reference that
    :func:`refine_matches` is tested against. Same contract (float32 / float64 tables only)."""
    B, H, W, Fd = D11.shape
    N = D21.shape[1]
    if radius == 0:
        return idx.clone()
    table = D11.reshape(B * H * W, Fd)
    if table.dtype not in (torch.float32, torch.float64):
        table = table.float()
    q_all = D21.to(table.dtype)
    offs = torch.arange(-radius, radius + 1, device=idx.device)
    off_u = offs.repeat_interleave(offs.numel())  # i (u offset) outer
    off_v = offs.repeat(offs.numel())  # j (v offset) inner
    out = torch.empty_like(idx)
    for b in range(B):
        base = b * H * W
        for start in range(0, N, chunk):
            sl = slice(start, min(N, start + chunk))
            c = idx[b, sl]
            q = q_all[b, sl]
            cu, cv = c % W, c // W
            best = torch.full(c.shape, _HALF_MIN, dtype=table.dtype, device=c.device)
            bu, bv = cu, cv
            for d in range(dilation_max, 0, -1):
                u = bu[:, None] + off_u * d
                v = bv[:, None] + off_v * d
                inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
                lin = torch.where(inside, u + W * v, torch.zeros_like(u)) + base
                cand = table.index_select(0, lin.reshape(-1)).reshape(*lin.shape, Fd)
                score = torch.bmm(cand, q[:, :, None])[..., 0]
                score = torch.where(inside, score, torch.full_like(score, -torch.inf))
                lmax, larg = score.max(dim=1)
                better = lmax > best
                best = torch.where(better, lmax, best)
                nu = torch.gather(u, 1, larg[:, None])[:, 0]
                nv = torch.gather(v, 1, larg[:, None])[:, 0]
                bu = torch.where(better, nu, bu)
                bv = torch.where(better, nv, bv)
            out[b, sl] = bu + W * bv
    return out


def match(X11: torch.Tensor, X21: torch.Tensor, D11: torch.Tensor | None, D21: torch.Tensor | None, *,
          idx_init: torch.Tensor | None = None, config: MatchingConfig | None = None) -> MatchResult:
    """Match every view-2 pixel into view 1 (projective match, distance test, descriptor refinement).

    ``X11, X21 [B, H, W, 3]`` (both in view 1's frame), ``D11, D21 [B, H, W, F]`` or ``None`` (then no refinement),
    ``idx_init [B, H*W]`` int64 warm start (default: identity, i.e. the same pixel).
    """
    cfg = (config or MatchingConfig()).resolved()  # unset refinement settings: MASt3R-SLAM's
    _check_maps(X11, X21)
    B, H, W, _ = X11.shape
    N = H * W
    if idx_init is None:
        idx_init = torch.arange(N, device=X11.device).expand(B, N)
    elif idx_init.shape != (B, N):
        raise FrontendError(f"matching: idx_init must be [B, H*W] = {(B, N)}, got {tuple(idx_init.shape)}")
    X11 = X11.float() if X11.dtype not in (torch.float32, torch.float64) else X11
    X21 = X21.to(X11.dtype)
    rays9 = ray_image(X11)
    targets, tnorm = safe_normalize(X21.reshape(B, N, 3))
    idx_init = idx_init.to(torch.long)
    uv0 = torch.stack([idx_init % W, idx_init // W], dim=-1).to(X11.dtype)
    uv, converged = projective_match(rays9, targets, uv0, max_iter=cfg.max_iter, lambda_init=cfg.lambda_init,
                                     convergence_thresh=cfg.convergence_thresh, compile_backend=cfg.match_compile)
    uv_i = uv.to(torch.long)  # truncation (= floor, since u, v >= 1)
    idx_proj = uv_i[..., 0] + W * uv_i[..., 1]
    X11f = X11.reshape(B, N, 3)
    matched = torch.gather(X11f, 1, idx_proj[..., None].expand(B, N, 3))
    dist = (matched - X21.reshape(B, N, 3)).norm(dim=-1)
    valid = converged & (dist < cfg.dist_thresh) & (tnorm > 0)  # a zero point has no ray: never a valid match
    if D11 is not None and D21 is not None and cfg.radius > 0:
        if D11.shape[:3] != (B, H, W) or D21.shape[:3] != (B, H, W):
            raise FrontendError(f"matching: descriptors must be [B, H, W, F] with B, H, W = {(B, H, W)}, "
                                f"got {tuple(D11.shape)} and {tuple(D21.shape)}")
        idx = refine_matches(D11, D21.reshape(B, N, -1), idx_proj, radius=cfg.radius,
                             dilation_max=cfg.dilation_max, chunk=cfg.refine_chunk,
                             compile_backend=cfg.refine_compile, table_dtype=_PRECISION[cfg.refine_precision])
    else:
        idx = idx_proj
    return MatchResult(idx=idx, valid=valid, idx_proj=idx_proj)


def match_quality(Q11: torch.Tensor, Q21: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Match quality ``Q[n] = sqrt(Q11[idx[n]] · Q21[n])`` (§5.5); ``Q11, Q21 [B, H*W]`` (or ``[B, H, W]``)."""
    B = idx.shape[0]
    q11 = Q11.reshape(B, -1)
    q21 = Q21.reshape(B, -1)
    return torch.sqrt(torch.gather(q11, 1, idx) * q21)


def kernels_in_use(config: MatchingConfig, *, device: torch.device | str = "cpu") -> dict[str, str | None]:
    """The kernels :func:`match` runs with ``config`` on ``device`` in this process: ``{"refine": backend or None,
    "match": backend or None}`` (None = eager: asked for, refinement off, or a compilation that failed here)."""
    cfg = config.resolved()
    dev = torch.device(device)
    kernels = {"refine": resolve_backend(cfg.refine_compile, dev) if cfg.radius else None,
               "match": resolve_backend(cfg.match_compile, dev)}
    for name, fn in (("refine", refine_levels), ("match", projective_step)):
        if kernels[name] is not None and failed(fn, kernels[name]):
            kernels[name] = None
    return kernels


def warm_up(config: MatchingConfig, *, height: int, width: int, desc_dim: int | None,
            device: torch.device | str = "cpu") -> dict[str, object]:
    """Compile the kernels ``config`` resolves to for ``width x height`` images (descriptors of ``desc_dim``
    floats, None = no refinement) by matching one synthetic pair, so that no frame waits for the compiler.

    Returns ``{"refine": backend or None, "match": backend or None, "seconds": float}``: the kernels that run
    (None = eager: asked for, or a compilation that failed and fell back, with :func:`match`'s warning) and the
    time it took (0 s and nothing run when both are eager).
    """
    cfg = config.resolved()
    dev = torch.device(device)
    kernels = {"refine": resolve_backend(cfg.refine_compile, dev) if desc_dim and cfg.radius else None,
               "match": resolve_backend(cfg.match_compile, dev)}
    if not any(kernels.values()):
        return {**kernels, "seconds": 0.0}
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(0)
    X11 = torch.rand((1, height, width, 3), generator=g) + torch.tensor([-0.5, -0.5, 1.0])
    X21 = X11 + 0.01 * torch.randn(X11.shape, generator=g)
    D = None
    if desc_dim:
        D = F.normalize(torch.randn((2, height, width, desc_dim), generator=g), dim=-1).to(dev)
    match(X11.to(dev), X21.to(dev), None if D is None else D[:1], None if D is None else D[1:], config=cfg)
    for name, fn in (("refine", refine_levels), ("match", projective_step)):
        if kernels[name] is not None and failed(fn, kernels[name]):
            kernels[name] = None  # it did not compile: the eager kernel runs (match() warned)
    return {**kernels, "seconds": time.perf_counter() - t0}
