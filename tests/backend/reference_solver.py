"""The first backend solver, kept verbatim as a private reference for equality tests of the fast path (tests only)."""

# ruff: noqa

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from backend.config import SolverConfig
from backend.errors import BackendError
from backend.graph import Correspondences
from geometry import sim3
from geometry.camera import Intrinsics


@dataclass(frozen=True)
class SolveResult:
    """Outcome of one global optimisation."""

    poses: torch.Tensor
    """``[N, 8]`` optimised ``T_world_cam`` (same dtype as the input)."""
    n_iters: int
    """Gauss-Newton iterations run."""
    costs: list[float]
    """Robust cost ``0.5·sum(w·e^2)`` at each linearisation point."""
    step_norms: list[float]
    """Norm of each full step."""
    fixed: list[int]
    """Keyframe ids held fixed."""
    optimised: list[int]
    """Keyframe ids optimised."""


# --------------------------------------------------------------------------------------------------------------------
# Residuals and local Jacobians (pure functions on batched tensors).


def ray_residuals(P: torch.Tensor, X_i: torch.Tensor, q: torch.Tensor, *, sigma_ray: float, sigma_dist: float
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray + distance residuals of predicted points ``P [..., 3]`` against measured points ``X_i [..., 3]``.

    Both are in keyframe ``i``'s camera frame; ``q [...]`` is the match quality (0 marks padding). Returns
    ``(e [..., 4], sqrt_info [..., 4])``; zero-length points get zero information and a zero residual (no NaN).
    """
    d = P.norm(dim=-1)
    di = X_i.norm(dim=-1)
    ok = (d > 0) & (di > 0) & (q > 0)
    d_safe = torch.where(ok, d, torch.ones_like(d))
    di_safe = torch.where(ok, di, torch.ones_like(di))
    e = torch.cat([P / d_safe[..., None] - X_i / di_safe[..., None], (d - di)[..., None]], dim=-1)
    e = torch.where(ok[..., None], e, torch.zeros_like(e))
    sq = torch.sqrt(torch.clamp(q, min=0.0)) * ok
    sqrt_info = torch.stack([sq / sigma_ray, sq / sigma_ray, sq / sigma_ray, sq / sigma_dist], dim=-1)
    return e, sqrt_info


def calib_residuals(P: torch.Tensor, target_uv: torch.Tensor, target_z: torch.Tensor, q: torch.Tensor, *,
                    K: Intrinsics, sigma_pixel: float, sigma_depth: float, pixel_border: float, depth_eps: float
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel + log-depth residuals of predicted points ``P [..., 3]`` (camera frame of ``i``).

    ``target_uv [..., 2]`` is the matched pixel ``(u, v)`` of keyframe ``i`` and ``target_z [...]`` its depth.
    Returns ``(e [..., 3], sqrt_info [..., 3])``; points with ``z <= depth_eps``, targets with
    ``target_z <= depth_eps`` and projections beyond the border get zero information and a zero residual.
    """
    x, y, zz = P.unbind(-1)
    ok = (zz > depth_eps) & (target_z > depth_eps) & (q > 0)
    z_safe = torch.where(ok, zz, torch.ones_like(zz))
    zt_safe = torch.where(ok, target_z, torch.ones_like(target_z))
    u = K.fx * x / z_safe + K.cx
    v = K.fy * y / z_safe + K.cy
    b = pixel_border
    ok = ok & (u > b) & (u < K.width - 1 - b) & (v > b) & (v < K.height - 1 - b)
    e = torch.stack([u - target_uv[..., 0], v - target_uv[..., 1], torch.log(z_safe) - torch.log(zt_safe)], dim=-1)
    e = torch.where(ok[..., None], e, torch.zeros_like(e))
    sq = torch.sqrt(torch.clamp(q, min=0.0)) * ok
    sqrt_info = torch.stack([sq / sigma_pixel, sq / sigma_pixel, sq / sigma_depth], dim=-1)
    return e, sqrt_info


def huber_weights(e: torch.Tensor, sqrt_info: torch.Tensor, *, k: float) -> torch.Tensor:
    """IRLS weights ``info · min(1, k/|x|)`` with ``x = sqrt_info·e`` (same shape as ``e``)."""
    x = (sqrt_info * e).abs()
    rob = torch.where(x < k, torch.ones_like(x), k / torch.clamp(x, min=1e-30))
    return sqrt_info * sqrt_info * rob


def constrain_to_rays(points: torch.Tensor, *, K: Intrinsics) -> torch.Tensor:
    """Replace each pixel's point by ``z·((u - cx)/fx, (v - cy)/fy, 1)``: ``[..., H·W, 3]`` -> same shape."""
    hw = points.shape[-2]
    if hw != K.width * K.height:
        raise BackendError(f"constrain_to_rays: pointmaps have {hw} pixels but the intrinsics are "
                           f"{K.width}x{K.height}; pass intrinsics of the network-resolution image")
    uv = pixel_grid(K.width, K.height, dtype=points.dtype, device=points.device)
    zz = points[..., 2:3]
    rays = torch.stack([(uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy, torch.ones_like(uv[:, 0])], dim=-1)
    return zz * rays


def pixel_grid(width: int, height: int, *, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """``[H·W, 2]`` pixel coordinates ``(u, v)`` in linear order ``u + W·v``."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


# --------------------------------------------------------------------------------------------------------------------
# Batching correspondences per edge.


@dataclass(frozen=True)
class _Chunk:
    edges: torch.Tensor  # [Ec] directed-edge ids
    flat_j: torch.Tensor  # [Ec, N] long, jj*HW + k (padding 0)
    flat_i: torch.Tensor  # [Ec, N] long, ii*HW + m
    m: torch.Tensor  # [Ec, N] long, pixel of i
    q: torch.Tensor  # [Ec, N] quality, 0 = padding


def subsample(corr: Correspondences, *, max_per_edge: int | None) -> Correspondences:
    """Keep at most ``max_per_edge`` correspondences per directed edge, evenly strided (None keeps all)."""
    if max_per_edge is None:
        return corr
    if max_per_edge < 1:
        raise BackendError(f"max_pixels_per_edge must be >= 1 or None, got {max_per_edge}")
    counts = corr.offsets[1:] - corr.offsets[:-1]
    if counts.numel() == 0 or int(counts.max()) <= max_per_edge:
        return corr
    sel, new_counts = [], []
    for a, n in zip(corr.offsets[:-1].tolist(), counts.tolist(), strict=True):
        stride = max(1, -(-n // max_per_edge))
        idx = torch.arange(a, a + n, stride)
        sel.append(idx)
        new_counts.append(idx.numel())
    keep = torch.cat(sel)
    offsets = torch.cumsum(torch.tensor([0] + new_counts, dtype=torch.long), 0)
    return Correspondences(ii=corr.ii, jj=corr.jj, offsets=offsets, k=corr.k[keep], m=corr.m[keep], q=corr.q[keep])


def _chunks(corr: Correspondences, hw: int, *, chunk_pixels: int, dtype: torch.dtype, device: torch.device
            ) -> list[_Chunk]:
    """Group consecutive directed edges so that ``n_edges x max_count <= chunk_pixels``; pad each group."""
    counts_t = corr.offsets[1:] - corr.offsets[:-1]
    counts = counts_t.tolist()
    bounds: list[tuple[int, int, int]] = []
    start, n_e = 0, corr.n_edges
    while start < n_e:
        stop, nmax = start, 0
        while stop < n_e:
            cand = max(nmax, counts[stop], 1)
            if stop > start and cand * (stop - start + 1) > chunk_pixels:
                break
            nmax, stop = cand, stop + 1
        bounds.append((start, stop, nmax))
        start = stop
    edge_of = torch.repeat_interleave(torch.arange(n_e), counts_t)
    rank = torch.arange(corr.k.numel()) - corr.offsets[:-1][edge_of]
    out: list[_Chunk] = []
    for start, stop, nmax in bounds:
        a, b = int(corr.offsets[start]), int(corr.offsets[stop])
        row = edge_of[a:b] - start
        col = rank[a:b]
        ec = stop - start
        k = torch.zeros(ec, nmax, dtype=torch.long)
        m = torch.zeros(ec, nmax, dtype=torch.long)
        q = torch.zeros(ec, nmax, dtype=dtype)
        k[row, col] = corr.k[a:b].long()
        m[row, col] = corr.m[a:b].long()
        q[row, col] = corr.q[a:b].to(dtype)
        edges = torch.arange(start, stop)
        ii = corr.ii[edges].cpu()[:, None]
        jj = corr.jj[edges].cpu()[:, None]
        out.append(_Chunk(edges=edges.to(device), flat_j=(jj * hw + k).to(device), flat_i=(ii * hw + m).to(device),
                          m=m.to(device), q=q.to(device)))
    return out


# --------------------------------------------------------------------------------------------------------------------
# Normal equations.


@dataclass(frozen=True)
class _Problem:
    points: torch.Tensor  # [N*HW, 3] (ray-constrained in calib mode)
    conf: torch.Tensor  # [N*HW]
    chunks: list[_Chunk]
    corr: Correspondences
    K: Intrinsics | None
    uv: torch.Tensor | None  # [HW, 2] pixel grid (calib)


@dataclass(frozen=True)
class _Static:
    """Per-chunk data that stays fixed during one solve (component-major, ``[Ec, c, N]``)."""

    Xj: torch.Tensor  # [Ec, 3, N] predicting points
    meas: torch.Tensor  # ray: [Ec, 3, N] unit rays of X_i; calib: [Ec, 2, N] target pixel (u, v)
    size: torch.Tensor  # ray: [Ec, N] |X_i|; calib: [Ec, N] log z_i
    q: torch.Tensor  # [Ec, N] quality, 0 = unused


def _static(prob: _Problem, ch: _Chunk, cfg: SolverConfig) -> _Static:
    Xj = prob.points[ch.flat_j]
    Xi = prob.points[ch.flat_i]
    q = ch.q
    if cfg.C_conf > 0:
        q = torch.where((prob.conf[ch.flat_i] > cfg.C_conf) & (prob.conf[ch.flat_j] > cfg.C_conf), q,
                        torch.zeros_like(q))
    if prob.K is None:
        di = Xi.norm(dim=-1)
        q = torch.where(di > 0, q, torch.zeros_like(q))
        ri = Xi / torch.where(di > 0, di, torch.ones_like(di))[..., None]
        return _Static(Xj=Xj.transpose(1, 2).contiguous(), meas=ri.transpose(1, 2).contiguous(), size=di, q=q)
    zi = Xi[..., 2]
    q = torch.where(zi > cfg.depth_eps, q, torch.zeros_like(q))
    logz = torch.log(torch.where(zi > cfg.depth_eps, zi, torch.ones_like(zi)))
    uv = prob.uv[ch.m]  # [Ec, N, 2]
    return _Static(Xj=Xj.transpose(1, 2).contiguous(), meas=uv.transpose(1, 2).contiguous(), size=logz, q=q)


def _robust_sqrt_weight(e: torch.Tensor, s: torch.Tensor | float, k: float) -> torch.Tensor:
    """``sqrt(info · min(1, k/|sqrt(info)·e|))`` for sqrt-information ``s``."""
    x = (e * s).abs()
    return s * torch.sqrt(torch.clamp(k / torch.clamp(x, min=1e-30), max=1.0))


def _gram(A: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A A^T [Ec, c, c], A b [Ec, c])`` for ``A [Ec, c, L]`` and ``b [Ec, L]``."""
    return torch.bmm(A, A.transpose(1, 2)), torch.bmm(A, b[..., None])[..., 0]


def _ray_system(P: torch.Tensor, st: _Static, cfg: SolverConfig
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local ``H [Ec, 7, 7]``, ``g [Ec, 7]`` and cost ``[Ec]`` of the ray + distance rows for points ``P``."""
    Ec, _, N = P.shape
    px, py, pz = P[:, 0], P[:, 1], P[:, 2]
    d = torch.sqrt(px * px + py * py + pz * pz)
    ok = (d > 0) & (st.q > 0)
    d = torch.where(ok, d, torch.ones_like(d))
    inv = 1.0 / d
    r = P * inv[:, None]  # [Ec, 3, N]
    sq = torch.sqrt(st.q) * ok
    e_ray = r - st.meas  # [Ec, 3, N]
    e_d = d - st.size
    w_ray = _robust_sqrt_weight(e_ray, (sq / cfg.sigma_ray)[:, None], cfg.huber)  # [Ec, 3, N]
    w_d = _robust_sqrt_weight(e_d, sq / cfg.sigma_dist, cfg.huber)
    rx, ry, rz = r[:, 0], r[:, 1], r[:, 2]
    w0, w1, w2 = w_ray[:, 0], w_ray[:, 1], w_ray[:, 2]
    a = w_ray * inv[:, None]
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    # Ray rows [(I - r r^T)/|P| | -[r]x | 0] (columns 0-5), each times its sqrt weight.
    A = P.new_empty(Ec, 6, 3, N)
    ra = r[:, :, None] * (r * a)[:, None]  # [Ec, 3(col), 3(row), N] = r_col * r_row * a_row
    A[:, 0] = -ra[:, 0]
    A[:, 1] = -ra[:, 1]
    A[:, 2] = -ra[:, 2]
    A[:, 0, 0] += a0
    A[:, 1, 1] += a1
    A[:, 2, 2] += a2
    # -[r]x rows: row0 = (0, rz, -ry), row1 = (-rz, 0, rx), row2 = (ry, -rx, 0).
    A[:, 3, 0] = 0.0
    A[:, 4, 0] = rz * w0
    A[:, 5, 0] = -ry * w0
    A[:, 3, 1] = -rz * w1
    A[:, 4, 1] = 0.0
    A[:, 5, 1] = rx * w1
    A[:, 3, 2] = ry * w2
    A[:, 4, 2] = -rx * w2
    A[:, 5, 2] = 0.0
    b_ray = (e_ray * w_ray).reshape(Ec, 3 * N)
    H6, g6 = _gram(A.reshape(Ec, 6, 3 * N), b_ray)
    # Distance row [r^T | 0 | |P|] on columns (0, 1, 2, 6).
    Ad = torch.cat([r * w_d[:, None], (d * w_d)[:, None]], dim=1)  # [Ec, 4, N]
    b_d = e_d * w_d
    H4, g4 = _gram(Ad, b_d)
    H = P.new_zeros(Ec, 7, 7)
    H[:, :6, :6] = H6
    H[:, :3, :3] += H4[:, :3, :3]
    H[:, :3, 6] = H4[:, :3, 3]
    H[:, 6, :3] = H4[:, 3, :3]
    H[:, 6, 6] = H4[:, 3, 3]
    g = P.new_zeros(Ec, 7)
    g[:, :6] = g6
    g[:, :3] += g4[:, :3]
    g[:, 6] = g4[:, 3]
    cost = 0.5 * ((b_ray * b_ray).sum(1) + (b_d * b_d).sum(1))
    return H, g, cost


def _calib_system(P: torch.Tensor, st: _Static, K: Intrinsics, cfg: SolverConfig
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local ``H [Ec, 7, 7]``, ``g [Ec, 7]`` and cost ``[Ec]`` of the pixel + log-depth rows for points ``P``."""
    Ec, _, N = P.shape
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    ok = (z > cfg.depth_eps) & (st.q > 0)
    z = torch.where(ok, z, torch.ones_like(z))
    iz = 1.0 / z
    xb, yb = x * iz, y * iz
    u = K.fx * xb + K.cx
    v = K.fy * yb + K.cy
    bd = cfg.pixel_border
    ok = ok & (u > bd) & (u < K.width - 1 - bd) & (v > bd) & (v < K.height - 1 - bd)
    sq = torch.sqrt(st.q) * ok
    e = P.new_empty(Ec, 3, N)
    e[:, 0] = u - st.meas[:, 0]
    e[:, 1] = v - st.meas[:, 1]
    e[:, 2] = torch.log(z) - st.size
    e = torch.where(ok[:, None], e, torch.zeros_like(e))
    sw = e.new_empty(e.shape)
    sw[:, :2] = _robust_sqrt_weight(e[:, :2], (sq / cfg.sigma_pixel)[:, None], cfg.huber)
    sw[:, 2] = _robust_sqrt_weight(e[:, 2], sq / cfg.sigma_depth, cfg.huber)
    w0, w1, w2 = sw.unbind(1)
    fx, fy = K.fx, K.fy
    A = P.new_zeros(Ec, 7, 3, N)
    A[:, 0, 0] = fx * iz * w0
    A[:, 2, 0] = -fx * xb * iz * w0
    A[:, 3, 0] = -fx * xb * yb * w0
    A[:, 4, 0] = fx * (1 + xb * xb) * w0
    A[:, 5, 0] = -fx * yb * w0
    A[:, 1, 1] = fy * iz * w1
    A[:, 2, 1] = -fy * yb * iz * w1
    A[:, 3, 1] = -fy * (1 + yb * yb) * w1
    A[:, 4, 1] = fy * xb * yb * w1
    A[:, 5, 1] = fy * xb * w1
    A[:, 2, 2] = iz * w2
    A[:, 3, 2] = yb * w2
    A[:, 4, 2] = -xb * w2
    A[:, 6, 2] = w2
    b = (e * sw).reshape(Ec, 3 * N)
    H, g = _gram(A.reshape(Ec, 7, 3 * N), b)
    return H, g, 0.5 * (b * b).sum(1)


def _edge_blocks(prob: _Problem, statics: list[_Static] | None, poses: torch.Tensor, cfg: SolverConfig
                 ) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Local per-directed-edge ``H [E, 7, 7]``, ``g [E, 7]`` (in float64) and the robust cost."""
    E = prob.corr.n_edges
    M = sim3.to_matrix(sim3.relative(poses[prob.corr.ii], poses[prob.corr.jj]))  # [E, 4, 4]
    sR, t = M[:, :3, :3], M[:, :3, 3:]
    H = torch.zeros(E, 7, 7, dtype=torch.float64, device=poses.device)
    g = torch.zeros(E, 7, dtype=torch.float64, device=poses.device)
    cost = 0.0
    for c, ch in enumerate(prob.chunks):
        st = statics[c] if statics is not None else _static(prob, ch, cfg)
        P = torch.baddbmm(t[ch.edges], sR[ch.edges], st.Xj)  # [Ec, 3, N]
        if prob.K is None:
            He, ge, ce = _ray_system(P, st, cfg)
        else:
            He, ge, ce = _calib_system(P, st, prob.K, cfg)
        H[ch.edges] = He.double()
        g[ch.edges] = ge.double()
        cost += float(ce.double().sum())
    return H, g, cost


def _assemble(prob: _Problem, poses: torch.Tensor, H_loc: torch.Tensor, g_loc: torch.Tensor, var_of: torch.Tensor,
              n_var: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Global ``H [7n, 7n]`` and ``g [7n]`` (float64) from local edge blocks; blocks of fixed nodes are dropped."""
    ii, jj = prob.corr.ii, prob.corr.jj
    Adj = sim3.adjoint(sim3.inverse(poses[ii])).double()  # [E, 7, 7]
    Hjj = Adj.transpose(1, 2) @ H_loc @ Adj
    gj = (Adj.transpose(1, 2) @ g_loc[..., None])[..., 0]
    vi, vj = var_of[ii], var_of[jj]
    dev = H_loc.device
    Hg = torch.zeros(n_var + 1, n_var + 1, 7, 7, dtype=torch.float64, device=dev)  # slot n_var = fixed (dropped)
    gg = torch.zeros(n_var + 1, 7, dtype=torch.float64, device=dev)
    vi_s = torch.where(vi < 0, n_var, vi)
    vj_s = torch.where(vj < 0, n_var, vj)
    flat = Hg.view(-1, 7, 7)
    s = n_var + 1
    flat.index_add_(0, vi_s * s + vi_s, Hjj)  # J_i = -J_j: H_ii = H_jj
    flat.index_add_(0, vj_s * s + vj_s, Hjj)
    flat.index_add_(0, vi_s * s + vj_s, -Hjj)
    flat.index_add_(0, vj_s * s + vi_s, -Hjj.transpose(1, 2))
    gg.index_add_(0, vi_s, -gj)
    gg.index_add_(0, vj_s, gj)
    Hm = Hg[:n_var, :n_var].permute(0, 2, 1, 3).reshape(7 * n_var, 7 * n_var)
    return Hm, gg[:n_var].reshape(-1)


def _solve_linear(H: torch.Tensor, g: torch.Tensor, *, dense_max: int) -> torch.Tensor:
    """``delta = -H^-1 g`` in float64; zeros if the system is not positive definite."""
    n = H.shape[0]
    if n <= dense_max:
        L, info = torch.linalg.cholesky_ex(H)
        if int(info) != 0:
            return torch.zeros_like(g)
        return -torch.cholesky_solve(g[:, None], L)[:, 0]
    import scipy.sparse
    import scipy.sparse.linalg

    Hn = H.cpu().numpy()
    S = scipy.sparse.csc_matrix(Hn)
    try:
        lu = scipy.sparse.linalg.splu(S, permc_spec="MMD_AT_PLUS_A")
        x = lu.solve(-g.cpu().numpy())
    except RuntimeError:  # singular factor
        return torch.zeros_like(g)
    if not np.all(np.isfinite(x)):
        return torch.zeros_like(g)
    return torch.from_numpy(x).to(g.device)


def _check_inputs(poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences) -> None:
    if poses.dim() != 2 or poses.shape[1] != 8:
        raise BackendError(f"solve: poses must be [N, 8], got {tuple(poses.shape)}")
    n = poses.shape[0]
    if points.dim() != 3 or points.shape[0] != n or points.shape[2] != 3:
        raise BackendError(f"solve: points must be [N={n}, HW, 3], got {tuple(points.shape)}")
    if conf.shape != points.shape[:2]:
        raise BackendError(f"solve: conf must be [N, HW] = {tuple(points.shape[:2])}, got {tuple(conf.shape)}")
    if corr.n_edges and (int(corr.ii.max()) >= n or int(corr.jj.max()) >= n or int(corr.ii.min()) < 0):
        raise BackendError(f"solve: an edge refers to a keyframe id outside [0, {n}); pass poses for every id")


@dataclass(frozen=True)
class _Setup:
    prob: _Problem
    statics: list[_Static] | None
    fixed: list[int]
    free: list[int]
    var_of: torch.Tensor


def _setup(poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
           config: SolverConfig, intrinsics: Intrinsics | None) -> _Setup:
    _check_inputs(poses, points, conf, corr)
    if config.use_calib and intrinsics is None:
        raise BackendError("solve: use_calib needs intrinsics; pass intrinsics= or set use_calib=False")
    if config.max_iters < 0 or config.n_fixed < 1:
        raise BackendError(f"solve: need max_iters >= 0 and n_fixed >= 1, got {config.max_iters}, {config.n_fixed}")
    dtype, dev = poses.dtype, poses.device
    n, hw = points.shape[0], points.shape[1]
    nodes = torch.unique(torch.cat([corr.ii, corr.jj])).tolist() if corr.n_edges else []
    fixed, free = nodes[: config.n_fixed], nodes[config.n_fixed:]
    var_of = torch.full((n,), -1, dtype=torch.long)
    if free:
        var_of[torch.tensor(free)] = torch.arange(len(free))
    pts = points.to(device=dev, dtype=dtype)
    K = intrinsics if config.use_calib else None
    uv = None
    if K is not None:
        pts = constrain_to_rays(pts, K=K)
        uv = pixel_grid(K.width, K.height, dtype=dtype, device=dev)
    cs = subsample(corr, max_per_edge=config.max_pixels_per_edge)
    cs = Correspondences(ii=cs.ii.to(dev), jj=cs.jj.to(dev), offsets=cs.offsets, k=cs.k, m=cs.m, q=cs.q)
    prob = _Problem(points=pts.reshape(-1, 3), conf=conf.to(device=dev, dtype=dtype).reshape(-1),
                    chunks=_chunks(cs, hw, chunk_pixels=config.chunk_pixels, dtype=dtype, device=dev),
                    corr=cs, K=K, uv=uv)
    n_pad = sum(ch.q.numel() for ch in prob.chunks)
    statics = None
    if n_pad * 8 * pts.element_size() <= config.cache_bytes:
        statics = [_static(prob, ch, config) for ch in prob.chunks]
    return _Setup(prob=prob, statics=statics, fixed=fixed, free=free, var_of=var_of.to(dev))


@dataclass(frozen=True)
class Linearisation:
    """The normal equations at the given poses (float64)."""

    H: torch.Tensor
    """``[7F, 7F]`` Gauss-Newton Hessian ``sum w J^T J`` over the ``F`` free keyframes."""
    g: torch.Tensor
    """``[7F]`` gradient ``sum w J^T e`` (the step is ``-H^-1 g``)."""
    cost: float
    """Robust cost ``0.5·sum(w·e^2)``."""
    free: list[int]
    """Keyframe ids of the blocks, in order."""


def linearise(*, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
              config: SolverConfig | None = None, intrinsics: Intrinsics | None = None) -> Linearisation:
    """Normal equations of the global problem at ``poses`` (the inner step of :func:`solve`)."""
    config = config or SolverConfig()
    st = _setup(poses, points, conf, corr, config, intrinsics)
    H_loc, g_loc, cost = _edge_blocks(st.prob, st.statics, poses, config)
    H, g = _assemble(st.prob, poses, H_loc, g_loc, st.var_of, len(st.free))
    return Linearisation(H=H, g=g, cost=cost, free=st.free)


def residuals(*, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
              config: SolverConfig | None = None, intrinsics: Intrinsics | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Residuals ``e [M, r]`` and sqrt-information ``[M, r]`` of every correspondence, in ``corr`` order.

    ``r`` is 4 (ray mode) or 3 (calibrated). Subsampling (``max_pixels_per_edge``) is ignored here.
    """
    config = config or SolverConfig()
    st = _setup(poses, points, conf, corr, replace(config, max_pixels_per_edge=None), intrinsics)
    prob = st.prob
    T_rel = sim3.relative(poses[prob.corr.ii], poses[prob.corr.jj])
    out_e, out_s = [], []
    for ch in prob.chunks:
        Xj, Xi = prob.points[ch.flat_j], prob.points[ch.flat_i]
        P = sim3.act(T_rel[ch.edges][:, None, :], Xj)
        q = ch.q
        if config.C_conf > 0:
            q = torch.where((prob.conf[ch.flat_i] > config.C_conf) & (prob.conf[ch.flat_j] > config.C_conf), q,
                            torch.zeros_like(q))
        if prob.K is None:
            e, si = ray_residuals(P, Xi, q, sigma_ray=config.sigma_ray, sigma_dist=config.sigma_dist)
        else:
            e, si = calib_residuals(P, prob.uv[ch.m], Xi[..., 2], q, K=prob.K, sigma_pixel=config.sigma_pixel,
                                       sigma_depth=config.sigma_depth, pixel_border=config.pixel_border,
                                       depth_eps=config.depth_eps)
        counts = (prob.corr.offsets[1:] - prob.corr.offsets[:-1])[ch.edges.cpu()]
        for r, c in enumerate(counts.tolist()):
            out_e.append(e[r, :c])
            out_s.append(si[r, :c])
    return torch.cat(out_e), torch.cat(out_s)


def solve(*, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
          config: SolverConfig | None = None, intrinsics: Intrinsics | None = None) -> SolveResult:
    """Optimise the poses of every keyframe touched by ``corr`` (see the module docstring for shapes).

    ``intrinsics`` (of the ``W x H`` network image, ``W·H = HW``) is required when ``config.use_calib``. Computation
    runs in the dtype and on the device of ``poses``; the normal equations are solved in float64.
    """
    config = config or SolverConfig()
    st = _setup(poses, points, conf, corr, config, intrinsics)
    if not st.free:
        return SolveResult(poses=poses.clone(), n_iters=0, costs=[], step_norms=[], fixed=st.fixed, optimised=[])
    T = poses.clone()
    free_t = torch.tensor(st.free, device=poses.device)
    costs: list[float] = []
    steps: list[float] = []
    for _ in range(config.max_iters):
        H_loc, g_loc, cost = _edge_blocks(st.prob, st.statics, T, config)
        Hm, gm = _assemble(st.prob, T, H_loc, g_loc, st.var_of, len(st.free))
        delta = _solve_linear(Hm, gm, dense_max=config.dense_solve_max)
        costs.append(cost)
        steps.append(float(delta.norm()))
        T[free_t] = sim3.retract(T[free_t], delta.reshape(-1, 7).to(T.dtype))
        if steps[-1] < config.delta_norm:
            break
    return SolveResult(poses=T, n_iters=len(steps), costs=costs, step_norms=steps, fixed=st.fixed,
                       optimised=st.free)
