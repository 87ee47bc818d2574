"""Global Gauss-Newton over keyframe Sim(3) poses (mast3r_slam.md §7.2-§7.3), fully vectorised.

Every directed edge ``(i, j)`` moves the points of keyframe ``j`` into keyframe ``i`` with ``T_ij = T_WCi^-1·T_WCj``
and compares them with the matched points of ``i``:

* ray mode (uncalibrated, 4 rows): ``e = (P/|P| - X_i/|X_i|, |P| - |X_i|)``, sqrt-information ``sqrt(q)/sigma_ray``
  for the ray rows and ``sqrt(q)/sigma_dist`` for the distance row;
* calibrated mode (3 rows): pointmaps are first constrained to their pixel rays (only MASt3R's depth is kept),
  ``e = (fx·x/z + cx - u_m, fy·y/z + cy - v_m, log z - log z_i[m])`` with ``sqrt(q)/sigma_pixel`` and
  ``sqrt(q)/sigma_depth``; points behind the camera or projecting more than ``-pixel_border`` pixels outside the image
  are dropped at every iteration.

Each scalar residual gets the IRLS Huber weight ``info · min(1, k/|sqrt(info)·e|)``. The per-edge 7x7 blocks are
reduced in the edge's local frame and moved to the two poses with the adjoint: ``J_j = J_local·Adj(T_WCi^-1)``,
``J_i = -J_j``. The normal equations are assembled per edge in float64, the smallest-id keyframe(s) held fixed, and
solved with a dense Cholesky (torch, small systems) or a sparse LU on the block matrix (SciPy); a failed
factorisation gives a zero step. Poses are updated with the left retraction ``T <- Exp(delta)·T``.

How it is fast (eager PyTorch, no custom kernels): every directed edge's correspondences are cut into rows of at most
``segment_pixels`` (padded with zero quality), so all edges batch alike; the row layout is built once per
:class:`~backend.graph.Correspondences` object and cached on it. Per solve, the pointmap data of every row is gathered
once (``_Static``). Per iteration and chunk of rows (``chunk_pixels``, sized for the L2 cache), the residual,
the robust sqrt-weights and the weighted Jacobian rows are written with ``out=`` into buffers allocated once per solve
(``_Workspace``; zero Jacobian entries are never rewritten), and one batched product ``[A; b][A; b]^T`` per row gives
``H``, ``g`` and the cost together. Rows are summed into edges with ``index_add_``; the block positions of the global
system are fixed per solve. ``tests/backend/reference_solver.py`` keeps the first implementation; the tests check
that both give the same normal equations and poses.

Shapes: ``poses [N, 8]`` (``T_world_cam`` per keyframe id), ``points [N, HW, 3]`` (canonical pointmaps, each in its
own camera frame, linear pixel index ``u + W·v``), ``conf [N, HW]`` (average confidences). Keyframe ids index these
tensors directly; keyframes that no edge touches are left alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
# Subsampling and the segmented layout.


def subsample(corr: Correspondences, *, max_per_edge: int | None) -> Correspondences:
    """Keep at most ``max_per_edge`` correspondences per directed edge, evenly strided (None keeps all).

    Edge ``e`` with ``n`` correspondences keeps every ``ceil(n / max_per_edge)``-th one, starting with the first.
    """
    if max_per_edge is None:
        return corr
    if max_per_edge < 1:
        raise BackendError(f"max_pixels_per_edge must be >= 1 or None, got {max_per_edge}")
    counts = corr.offsets[1:] - corr.offsets[:-1]
    if counts.numel() == 0 or int(counts.max()) <= max_per_edge:
        return corr
    stride = torch.clamp((counts + max_per_edge - 1) // max_per_edge, min=1)
    new_counts = (counts + stride - 1) // stride
    edge = torch.repeat_interleave(torch.arange(counts.numel()), new_counts)
    new_off = torch.zeros(counts.numel() + 1, dtype=torch.long)
    torch.cumsum(new_counts, 0, out=new_off[1:])
    rank = torch.arange(int(new_off[-1])) - new_off[:-1][edge]
    keep = corr.offsets[:-1][edge] + rank * stride[edge]
    return Correspondences(ii=corr.ii, jj=corr.jj, offsets=new_off, k=corr.k[keep], m=corr.m[keep], q=corr.q[keep])


@dataclass(frozen=True)
class _Layout:
    """Correspondences cut into rows of at most ``S`` (padded with ``q = 0``); each row belongs to one edge."""

    ii: torch.Tensor  # [E] long, measured keyframe per directed edge (on the solve's device)
    jj: torch.Tensor  # [E] long, predicting keyframe per directed edge
    row_edge: torch.Tensor  # [R] long, directed edge of each row
    flat_j: torch.Tensor  # [R, S] long, jj*HW + k (padding 0)
    flat_i: torch.Tensor  # [R, S] long, ii*HW + m
    m: torch.Tensor  # [R, S] long, pixel of i
    q: torch.Tensor  # [R, S] quality, 0 = padding
    rows_per_chunk: int


def _layout(corr: Correspondences, hw: int, *, segment: int, chunk_pixels: int, dtype: torch.dtype,
            device: torch.device) -> _Layout:
    """Cut every directed edge's correspondences into rows of ``S = min(segment, max count)`` (all vectorised)."""
    counts = (corr.offsets[1:] - corr.offsets[:-1]).cpu()
    n_max = int(counts.max()) if counts.numel() else 0
    S = max(1, min(int(segment), n_max))
    n_seg = (counts + S - 1) // S
    row_edge = torch.repeat_interleave(torch.arange(counts.numel()), n_seg)
    seg_off = torch.cumsum(n_seg, 0) - n_seg
    rank = torch.arange(row_edge.numel()) - seg_off[row_edge]
    start = corr.offsets[:-1].cpu()[row_edge] + rank * S
    length = torch.minimum(counts[row_edge] - rank * S, torch.tensor(S))
    col = torch.arange(S)
    valid = col[None, :] < length[:, None]
    src = torch.where(valid, start[:, None] + col[None, :], torch.zeros((), dtype=torch.long))
    k = corr.k.cpu().long()[src]
    m = corr.m.cpu().long()[src]
    q = torch.where(valid, corr.q.cpu().to(dtype)[src], torch.zeros((), dtype=dtype))
    ii = corr.ii.cpu()[row_edge][:, None]
    jj = corr.jj.cpu()[row_edge][:, None]
    return _Layout(ii=corr.ii.to(device), jj=corr.jj.to(device), row_edge=row_edge.to(device),
                   flat_j=(jj * hw + k).to(device), flat_i=(ii * hw + m).to(device),
                   m=m.to(device), q=q.to(device), rows_per_chunk=max(1, int(chunk_pixels) // S))


# --------------------------------------------------------------------------------------------------------------------
# Per-row data fixed during one solve, and the per-iteration kernels.


@dataclass(frozen=True)
class _Static:
    """Rows ``[a:b]`` of the problem, component-major ``[Rc, c, S]``."""

    Xj: torch.Tensor  # [Rc, 3, S] predicting points (ray-constrained in calib mode)
    meas: torch.Tensor  # ray: [Rc, 4, S] (unit ray of X_i, |X_i|); calib: [Rc, 3, S] (u_m, v_m, log z_i)
    sqrt_info: torch.Tensor  # [Rc, c, S] sqrt(q)/sigma per residual row, 0 = unused
    sqrt_info_k: torch.Tensor  # [Rc, c, S] sqrt_info * sqrt(huber)


@dataclass(frozen=True)
class _Problem:
    points: torch.Tensor  # [N*HW, 3] (ray-constrained in calib mode)
    conf: torch.Tensor  # [N*HW]
    layout: _Layout
    corr: Correspondences
    K: Intrinsics | None
    uv: torch.Tensor | None  # [HW, 2] pixel grid (calib)

    def chunks(self) -> list[tuple[int, int]]:
        R, rc = self.layout.row_edge.numel(), self.layout.rows_per_chunk
        return [(a, min(a + rc, R)) for a in range(0, R, rc)]


def _static(prob: _Problem, a: int, b: int, cfg: SolverConfig) -> _Static:
    lay = prob.layout
    Rc, S = b - a, lay.q.shape[1]
    fj, fi = lay.flat_j[a:b].reshape(-1), lay.flat_i[a:b].reshape(-1)
    Xj = prob.points.index_select(0, fj).reshape(Rc, S, 3).transpose(1, 2).contiguous()
    Xi = prob.points.index_select(0, fi).reshape(Rc, S, 3)
    q = lay.q[a:b]
    if cfg.C_conf > 0:
        ok_c = (prob.conf.index_select(0, fi) > cfg.C_conf) & (prob.conf.index_select(0, fj) > cfg.C_conf)
        q = torch.where(ok_c.reshape(Rc, S), q, torch.zeros_like(q))
    if prob.K is None:
        di = torch.linalg.vector_norm(Xi, dim=-1)
        q = torch.where(di > 0, q, torch.zeros_like(q))
        ri = Xi / torch.where(di > 0, di, torch.ones_like(di))[..., None]
        meas = torch.cat([ri.transpose(1, 2), di[:, None]], dim=1).contiguous()
        sq = torch.sqrt(q)[:, None]
        sig = torch.tensor([cfg.sigma_ray] * 3 + [cfg.sigma_dist], dtype=q.dtype, device=q.device)[None, :, None]
    else:
        zi = Xi[..., 2]
        q = torch.where(zi > cfg.depth_eps, q, torch.zeros_like(q))
        logz = torch.log(torch.where(zi > cfg.depth_eps, zi, torch.ones_like(zi)))
        uv = prob.uv.index_select(0, lay.m[a:b].reshape(-1)).reshape(Rc, S, 2)
        meas = torch.cat([uv.transpose(1, 2), logz[:, None]], dim=1).contiguous()
        sq = torch.sqrt(q)[:, None]
        sig = torch.tensor([cfg.sigma_pixel] * 2 + [cfg.sigma_depth], dtype=q.dtype, device=q.device)[None, :, None]
    sqrt_info = (sq / sig).contiguous()
    return _Static(Xj=Xj, meas=meas, sqrt_info=sqrt_info, sqrt_info_k=sqrt_info * math.sqrt(cfg.huber))


class _Workspace:
    """Buffers for one chunk of rows, allocated once per solve and reused (the zero entries of ``A`` stay zero)."""

    def __init__(self, rows: int, S: int, n_res: int, dtype: torch.dtype, device: torch.device) -> None:
        def e(*shape: int) -> torch.Tensor:
            return torch.empty(rows, *shape, dtype=dtype, device=device)

        self.P, self.E, self.SW = e(3, S), e(n_res, S), e(n_res, S)
        self.RD = e(4, S)  # ray: (r, |P|)
        self.inv = e(1, S)
        self.t3a, self.t3b = e(3, S), e(3, S)
        self.t2a, self.t2b = e(2, S), e(2, S)
        self.t1 = e(1, S)
        # Rows of sqrt(w)·J (7 columns) and sqrt(w)·e (8th row), per residual row and correspondence. Each line
        # is padded by 16 zeros: with power-of-two strides the strided writes below alias in the CPU caches.
        self.A_full = torch.zeros(rows, 8, n_res, S + 16, dtype=dtype, device=device)
        self.A = self.A_full[..., :S]
        self.G = e(8, 8)


def _ray_kernel(sR: torch.Tensor, t: torch.Tensor, st: _Static, ws: _Workspace, k: float) -> torch.Tensor:
    """``G [Rc, 8, 8] = [A; b][A; b]^T`` of the ray + distance rows (``H = G[:7, :7]``, ``g = G[:7, 7]``,
    ``sum w e^2 = G[7, 7]``) for rows with local poses ``sR [Rc, 3, 3]``, ``t [Rc, 3, 1]``."""
    Rc = st.Xj.shape[0]
    P, RD, E, SW, inv, a, nar = (x[:Rc] for x in (ws.P, ws.RD, ws.E, ws.SW, ws.inv, ws.t3a, ws.t3b))
    A = ws.A[:Rc]
    torch.bmm(sR, st.Xj, out=P).add_(t)  # (baddbmm first copies t into P)
    d = RD[:, 3]
    torch.mul(P[:, 0], P[:, 0], out=d)  # (vector_norm over a middle dimension is slow on the CPU)
    d.addcmul_(P[:, 1], P[:, 1]).addcmul_(P[:, 2], P[:, 2]).sqrt_()
    torch.clamp(d[:, None], min=1e-30, out=inv)
    inv.reciprocal_()
    r = RD[:, :3]
    torch.mul(P, inv, out=r)
    torch.sub(RD, st.meas, out=E)
    # sqrt of the IRLS Huber weight: s·sqrt(min(1, k/|s·e|)) = s·sqrt(k)/sqrt(max(|s·e|, k)).
    torch.mul(E, st.sqrt_info, out=SW)
    SW.abs_().clamp_(min=k).rsqrt_().mul_(st.sqrt_info_k)
    torch.mul(E, SW, out=A[:, 7])
    w = SW[:, :3]
    # Ray rows, translation columns: sqrt(w_c)/|P| · (delta_ca - r_c r_a).
    torch.mul(w, inv, out=a)
    torch.mul(a, r, out=nar)
    nar.neg_()
    torch.mul(nar[:, None], r[:, :, None], out=A[:, 0:3, 0:3])
    torch.diagonal(A[:, 0:3, 0:3], dim1=1, dim2=2).add_(a.transpose(1, 2))
    # Ray rows, rotation columns: -[r]x, rows (0, rz, -ry), (-rz, 0, rx), (ry, -rx, 0).
    rx, ry, rz = r[:, 0], r[:, 1], r[:, 2]
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    torch.mul(rz, w0, out=A[:, 4, 0])
    torch.mul(ry, w0, out=A[:, 5, 0]).neg_()
    torch.mul(rz, w1, out=A[:, 3, 1]).neg_()
    torch.mul(rx, w1, out=A[:, 5, 1])
    torch.mul(ry, w2, out=A[:, 3, 2])
    torch.mul(rx, w2, out=A[:, 4, 2]).neg_()
    # Distance row: (r^T, 0, |P|).
    torch.mul(r, SW[:, 3:4], out=A[:, 0:3, 3])
    torch.mul(d, SW[:, 3], out=A[:, 6, 3])
    A2 = ws.A_full[:Rc].view(Rc, 8, -1)
    return torch.bmm(A2, A2.transpose(1, 2), out=ws.G[:Rc])


def _calib_kernel(sR: torch.Tensor, t: torch.Tensor, st: _Static, ws: _Workspace, K: Intrinsics,
                  cfg: SolverConfig) -> torch.Tensor:
    """Like :func:`_ray_kernel` for the pixel + log-depth rows (points behind the camera or beyond the border get
    zero weight)."""
    Rc = st.Xj.shape[0]
    P, E, SW, iz, XY, UV, tmp = (x[:Rc] for x in (ws.P, ws.E, ws.SW, ws.inv, ws.t2a, ws.t2b, ws.t3a))
    A = ws.A[:Rc]
    dt, dev = P.dtype, P.device
    torch.bmm(sR, st.Xj, out=P).add_(t)  # (baddbmm first copies t into P)
    z = P[:, 2:3]
    ok = z > cfg.depth_eps  # [Rc, 1, S]
    torch.where(ok, z, torch.ones((), dtype=dt, device=dev), out=iz)
    torch.log(iz, out=tmp[:, 2:3])
    iz.reciprocal_()
    torch.mul(P[:, :2], iz, out=XY)
    f = torch.tensor([K.fx, K.fy], dtype=dt, device=dev)[None, :, None]
    c = torch.tensor([K.cx, K.cy], dtype=dt, device=dev)[None, :, None]
    torch.addcmul(c, XY, f, out=UV)
    bd = cfg.pixel_border
    ctr = torch.tensor([(K.width - 1) / 2, (K.height - 1) / 2], dtype=dt, device=dev)[None, :, None]
    inside = ((UV - ctr).abs_() < ctr - bd).all(dim=1, keepdim=True)
    ok = ok & inside
    torch.sub(UV, st.meas[:, :2], out=E[:, :2])
    torch.sub(tmp[:, 2], st.meas[:, 2], out=E[:, 2])
    torch.mul(E, st.sqrt_info, out=SW)
    SW.abs_().clamp_(min=cfg.huber).rsqrt_().mul_(st.sqrt_info_k).mul_(ok)
    torch.mul(E, SW, out=A[:, 7])
    swf, t2 = tmp[:, :2], ws.t2b[:Rc]  # UV is no longer needed: reuse its buffer
    torch.mul(SW[:, :2], f, out=swf)  # (fx·w0, fy·w1)
    torch.mul(swf, iz, out=t2)
    torch.diagonal(A[:, 0:2, 0:2], dim1=1, dim2=2).copy_(t2.transpose(1, 2))
    torch.mul(t2, XY, out=A[:, 2, 0:2]).neg_()
    xb, yb = XY[:, 0], XY[:, 1]
    xy = ws.t1[:Rc, 0]
    torch.mul(xb, yb, out=xy)
    torch.mul(swf[:, 0], xy, out=A[:, 3, 0]).neg_()
    torch.mul(swf[:, 1], xy, out=A[:, 4, 1])
    torch.addcmul(torch.ones((), dtype=dt, device=dev), XY, XY, out=t2)
    t2.mul_(swf)
    A[:, 4, 0].copy_(t2[:, 0])
    torch.neg(t2[:, 1], out=A[:, 3, 1])
    torch.mul(swf[:, 0], yb, out=A[:, 5, 0]).neg_()
    torch.mul(swf[:, 1], xb, out=A[:, 5, 1])
    w2 = SW[:, 2]
    torch.mul(iz[:, 0], w2, out=A[:, 2, 2])
    torch.mul(yb, w2, out=A[:, 3, 2])
    torch.mul(xb, w2, out=A[:, 4, 2]).neg_()
    A[:, 6, 2].copy_(w2)
    A2 = ws.A_full[:Rc].view(Rc, 8, -1)
    return torch.bmm(A2, A2.transpose(1, 2), out=ws.G[:Rc])


# --------------------------------------------------------------------------------------------------------------------
# Normal equations.


def _edge_blocks(prob: _Problem, statics: list[_Static] | None, ws: _Workspace, poses: torch.Tensor,
                 cfg: SolverConfig) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Local per-directed-edge ``H [E, 7, 7]``, ``g [E, 7]`` (in float64) and the robust cost."""
    E = prob.corr.n_edges
    lay = prob.layout
    M = sim3.to_matrix(sim3.relative(poses[lay.ii], poses[lay.jj]))  # [E, 4, 4]
    Mr = M[lay.row_edge]
    sR, t = Mr[:, :3, :3].contiguous(), Mr[:, :3, 3:].contiguous()
    G = torch.empty(lay.row_edge.numel(), 8, 8, dtype=poses.dtype, device=poses.device)
    for c, (a, b) in enumerate(prob.chunks()):
        st = statics[c] if statics is not None else _static(prob, a, b, cfg)
        if prob.K is None:
            G[a:b] = _ray_kernel(sR[a:b], t[a:b], st, ws, cfg.huber)
        else:
            G[a:b] = _calib_kernel(sR[a:b], t[a:b], st, ws, prob.K, cfg)
    Gd = G.double()
    H = torch.zeros(E, 7, 7, dtype=torch.float64, device=poses.device).index_add_(0, lay.row_edge, Gd[:, :7, :7])
    g = torch.zeros(E, 7, dtype=torch.float64, device=poses.device).index_add_(0, lay.row_edge, Gd[:, :7, 7])
    return H, g, 0.5 * float(Gd[:, 7, 7].sum())


@dataclass(frozen=True)
class _System:
    """The normal equations as ``nb`` non-zero 7x7 blocks of the ``[7n, 7n]`` matrix (float64)."""

    rows: torch.Tensor  # [nb] long, block row (free-keyframe position), sorted by (row, col)
    cols: torch.Tensor  # [nb] long, block column
    blocks: torch.Tensor  # [nb, 7, 7]
    g: torch.Tensor  # [7n]
    n_var: int

    def dense(self) -> torch.Tensor:
        n = self.n_var
        H = torch.zeros(n * n, 7, 7, dtype=torch.float64, device=self.blocks.device)
        H[self.rows * n + self.cols] = self.blocks
        return H.view(n, n, 7, 7).permute(0, 2, 1, 3).reshape(7 * n, 7 * n)


@dataclass(frozen=True)
class _BlockIndex:
    """Where each directed edge's four 7x7 blocks go (fixed for one solve)."""

    keep: torch.Tensor  # [4E] bool, block touches no fixed keyframe
    inv: torch.Tensor  # [kept] long, position among the unique blocks
    rows: torch.Tensor  # [nb] long
    cols: torch.Tensor  # [nb] long
    gi: torch.Tensor  # [E] long, gradient slot of ii (n_var = fixed)
    gj: torch.Tensor  # [E] long, gradient slot of jj
    n_var: int


def _block_index(lay: _Layout, var_of: torch.Tensor, n_var: int) -> _BlockIndex:
    vi, vj = var_of[lay.ii], var_of[lay.jj]
    s = n_var + 1  # slot n_var = fixed (dropped)
    vi_s = torch.where(vi < 0, n_var, vi)
    vj_s = torch.where(vj < 0, n_var, vj)
    keys = torch.cat([vi_s * s + vi_s, vj_s * s + vj_s, vi_s * s + vj_s, vj_s * s + vi_s])
    keep = (keys // s < n_var) & (keys % s < n_var)
    uk, inv = torch.unique(keys[keep], return_inverse=True)
    return _BlockIndex(keep=keep, inv=inv, rows=uk // s, cols=uk % s, gi=vi_s, gj=vj_s, n_var=n_var)


def _assemble(prob: _Problem, poses: torch.Tensor, H_loc: torch.Tensor, g_loc: torch.Tensor, bi: _BlockIndex
              ) -> _System:
    """Global normal equations (float64) from local edge blocks; blocks of fixed nodes are dropped."""
    Adj = sim3.adjoint(sim3.inverse(poses[prob.layout.ii])).double()  # [E, 7, 7]
    AdjT = Adj.transpose(1, 2)
    Hjj = AdjT @ H_loc @ Adj
    gj = (AdjT @ g_loc[..., None])[..., 0]
    vals = torch.cat([Hjj, Hjj, -Hjj, -Hjj.transpose(1, 2)])  # J_i = -J_j: H_ii = H_jj
    blocks = torch.zeros(bi.rows.numel(), 7, 7, dtype=torch.float64, device=H_loc.device)
    blocks.index_add_(0, bi.inv, vals[bi.keep])
    gg = torch.zeros(bi.n_var + 1, 7, dtype=torch.float64, device=H_loc.device)
    gg.index_add_(0, torch.cat([bi.gi, bi.gj]), torch.cat([-gj, gj]))
    return _System(rows=bi.rows, cols=bi.cols, blocks=blocks, g=gg[:bi.n_var].reshape(-1), n_var=bi.n_var)


def _solve_linear(system: _System, *, dense_max: int) -> torch.Tensor:
    """``delta = -H^-1 g`` in float64; zeros if the system is not positive definite (or singular).

    Up to ``dense_max`` unknowns: dense Cholesky (torch); above: SciPy's sparse LU on the block matrix, built
    directly from the blocks (never densified).
    """
    g = system.g
    n = g.shape[0]
    if n <= dense_max:
        L, info = torch.linalg.cholesky_ex(system.dense())
        if int(info) != 0:
            return torch.zeros_like(g)
        return -torch.cholesky_solve(g[:, None], L)[:, 0]
    import scipy.sparse
    import scipy.sparse.linalg

    rows = system.rows.cpu().numpy()
    indptr = np.zeros(system.n_var + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=system.n_var), out=indptr[1:])
    S = scipy.sparse.bsr_matrix((system.blocks.cpu().numpy(), system.cols.cpu().numpy(), indptr), shape=(n, n))
    try:
        lu = scipy.sparse.linalg.splu(S.tocsc(), permc_spec="MMD_AT_PLUS_A")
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
    workspace: _Workspace
    blocks: _BlockIndex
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
    if config.segment_pixels < 1 or config.chunk_pixels < 1:
        raise BackendError(f"solve: segment_pixels and chunk_pixels must be >= 1, got {config.segment_pixels}, "
                           f"{config.chunk_pixels}")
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
    key = ("layout", hw, config.segment_pixels, config.chunk_pixels, dtype, str(dev))
    lay = cs.cache.get(key)
    if lay is None:
        lay = _layout(cs, hw, segment=config.segment_pixels, chunk_pixels=config.chunk_pixels, dtype=dtype,
                      device=dev)
        cs.cache.clear()  # one layout per correspondence set
        cs.cache[key] = lay
    prob = _Problem(points=pts.reshape(-1, 3), conf=conf.to(device=dev, dtype=dtype).reshape(-1), layout=lay,
                    corr=cs, K=K, uv=uv)
    statics = None
    # 15 numbers per correspondence stay in memory (points, measurements, two sqrt-informations).
    if lay.q.numel() * 15 * pts.element_size() <= config.cache_bytes:
        statics = [_static(prob, a, b, config) for a, b in prob.chunks()]
    ws = _Workspace(min(lay.rows_per_chunk, max(lay.row_edge.numel(), 1)), int(lay.q.shape[1]),
                    3 if K is not None else 4, dtype, dev)
    return _Setup(prob=prob, statics=statics, workspace=ws, blocks=_block_index(lay, var_of.to(dev), len(free)),
                  fixed=fixed, free=free, var_of=var_of.to(dev))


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
    H_loc, g_loc, cost = _edge_blocks(st.prob, st.statics, st.workspace, poses, config)
    system = _assemble(st.prob, poses, H_loc, g_loc, st.blocks)
    return Linearisation(H=system.dense(), g=system.g, cost=cost, free=st.free)


def residuals(*, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
              config: SolverConfig | None = None, intrinsics: Intrinsics | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Residuals ``e [M, r]`` and sqrt-information ``[M, r]`` of every correspondence, in ``corr`` order.

    ``r`` is 4 (ray mode) or 3 (calibrated). Subsampling (``max_pixels_per_edge``) is ignored here. Computed with
    the plain per-correspondence functions (:func:`ray_residuals`, :func:`calib_residuals`), not the solver's
    kernels, so that it can check them.
    """
    config = config or SolverConfig()
    _check_inputs(poses, points, conf, corr)
    if config.use_calib and intrinsics is None:
        raise BackendError("residuals: use_calib needs intrinsics; pass intrinsics= or set use_calib=False")
    dtype, dev = poses.dtype, poses.device
    hw = points.shape[1]
    pts = points.to(device=dev, dtype=dtype)
    K = intrinsics if config.use_calib else None
    if K is not None:
        pts = constrain_to_rays(pts, K=K)
    pts = pts.reshape(-1, 3)
    cf = conf.to(device=dev, dtype=dtype).reshape(-1)
    edge = corr.edge_of().to(dev)
    ii, jj = corr.ii.to(dev)[edge], corr.jj.to(dev)[edge]
    T_rel = sim3.relative(poses[corr.ii.to(dev)], poses[corr.jj.to(dev)])
    k, m = corr.k.to(dev).long(), corr.m.to(dev).long()
    fj, fi = jj * hw + k, ii * hw + m
    Xj, Xi = pts[fj], pts[fi]
    P = sim3.act(T_rel[edge], Xj)
    q = corr.q.to(device=dev, dtype=dtype)
    if config.C_conf > 0:
        q = torch.where((cf[fi] > config.C_conf) & (cf[fj] > config.C_conf), q, torch.zeros_like(q))
    if K is None:
        return ray_residuals(P, Xi, q, sigma_ray=config.sigma_ray, sigma_dist=config.sigma_dist)
    uv = pixel_grid(K.width, K.height, dtype=dtype, device=dev)[m]
    return calib_residuals(P, uv, Xi[..., 2], q, K=K, sigma_pixel=config.sigma_pixel, sigma_depth=config.sigma_depth,
                           pixel_border=config.pixel_border, depth_eps=config.depth_eps)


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
        H_loc, g_loc, cost = _edge_blocks(st.prob, st.statics, st.workspace, T, config)
        system = _assemble(st.prob, T, H_loc, g_loc, st.blocks)
        delta = _solve_linear(system, dense_max=config.dense_solve_max)
        costs.append(cost)
        steps.append(float(delta.norm()))
        T[free_t] = sim3.retract(T[free_t], delta.reshape(-1, 7).to(T.dtype))
        if steps[-1] < config.delta_norm:
            break
    return SolveResult(poses=T, n_iters=len(steps), costs=costs, step_norms=steps, fixed=st.fixed,
                       optimised=st.free)
