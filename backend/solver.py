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
solved with a dense Cholesky (torch, small systems) or SciPy's sparse LU in symmetric mode
(:mod:`backend.normal_equations`); a failed factorisation gives a zero step. By default a step that raises the
Huber cost is refused and retried with Marquardt damping (``SolverConfig.step_control``; MASt3R-SLAM takes every
step). Poses are updated with the left retraction ``T <- Exp(delta)·T``; during a solve they are kept in float64.

How it is fast (eager PyTorch, no custom kernels), per solve of ~400k correspondences (100 keyframes, 1024 per
directed edge) on one CPU core: ~80 % of an iteration is the per-correspondence work of :mod:`backend.rows`. Every
directed edge's correspondences are cut into rows of at most ``segment_pixels`` slots, so all edges batch alike; the
row layout (and constants derived from the frozen match qualities) is built once per
:class:`~backend.graph.Correspondences` object and cached on it. Per solve, the pointmap data of every slot is
gathered once and a :class:`~backend.rows.RowProgram` binds, per chunk of ``chunk_pixels`` slots, every ``out=``
call of an iteration to views of buffers allocated once; an iteration then runs those calls and two batched Gram
products per row (the wide rows without a scale column, the narrow row with 4 columns), sums rows into edges with
one ``index_add_`` and scatters them into the global system through a pattern fixed per solve. The small pose
arithmetic (relative poses, adjoints, retraction) is NumPy float64 (:mod:`backend.posemath`).
``tests/backend/reference_solver.py`` keeps the first implementation; the tests check that both give the same
normal equations and poses.

Shapes: ``poses [N, 8]`` (``T_world_cam`` per keyframe id), ``points [N, HW, 3]`` (canonical pointmaps, each in its
own camera frame, linear pixel index ``u + W·v``), ``conf [N, HW]`` (average confidences). Keyframe ids index these
tensors directly; keyframes that no edge touches are left alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from backend import posemath
from backend.config import SolverConfig
from backend.errors import BackendError
from backend.graph import Correspondences
from backend.normal_equations import Pattern, System, assemble, build_pattern, solve_step
from backend.rows import WIDE_COLS, Problem, RowProgram, build_layout, mode_of, program_key, static_bytes
from geometry import sim3
from geometry.camera import Intrinsics
from geometry.host import to_numpy
from geometry.rays import constrain_to_rays, pixel_grid
from geometry.robust import huber_weight


@dataclass(frozen=True)
class SolveResult:
    """Outcome of one global optimisation."""

    poses: torch.Tensor
    """``[N, 8]`` optimised ``T_world_cam`` (same dtype as the input)."""
    n_iters: int
    """Iterations run (steps solved; with ``levenberg-marquardt`` refused tries count too)."""
    costs: list[float]
    """``gauss-newton``: the IRLS cost ``0.5·sum(w·e^2)`` at each linearisation point; ``levenberg-marquardt``: the
    Huber cost (:func:`robust_cost`) at the start and at every accepted point, so the list never increases."""
    step_norms: list[float]
    """Norm of each step solved (accepted or, with ``levenberg-marquardt``, refused)."""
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
    return sqrt_info * sqrt_info * huber_weight(sqrt_info * e, k)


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


def _edge_blocks(setup: _Setup, T64: np.ndarray, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Local per-directed-edge ``H [E, 7, 7]``, ``g [E, 7]`` (float64) and the robust cost ``0.5·sum(w e^2)`` at
    the poses ``T64 [N, 8]`` (NumPy float64).

    The rows' Grams (:class:`backend.rows.RowProgram`) are summed into edges in float64 and scattered into the
    ``[8, 8]`` block ``[[H, g], [g^T, sum w e^2]]`` of each edge by one product with a constant 0/1 matrix.
    """
    lay = setup.prob.layout
    dev = lay.row_edge.device
    M = torch.from_numpy(posemath.relative_matrices(T64, setup.ii_np, setup.jj_np)).to(device=dev, dtype=dtype)
    G7, G5 = setup.program.run(M)
    R, E = G7.shape[0], setup.ii_np.shape[0]
    G = torch.cat([G7.reshape(R, 49), G5.reshape(R, 25)], dim=1).double()
    blk = (torch.zeros(E, 74, dtype=torch.float64, device=dev).index_add_(0, lay.row_edge, G) @ setup.scatter)
    blk = blk.view(E, 8, 8)
    return blk[:, :7, :7], blk[:, :7, 7], 0.5 * float(blk[:, 7, 7].sum())


def _scatter_matrix(narrow_cols: tuple[int, ...], device: torch.device) -> torch.Tensor:
    """``[74, 64]`` 0/1 matrix taking a row's ``[G7 (49), G5 (25)]`` to its ``[8, 8]`` edge block."""
    P = torch.zeros(74, 64, dtype=torch.float64)
    i5 = (*narrow_cols, 7)
    for a in range(7):
        for b in range(7):
            P[7 * a + b, 8 * WIDE_COLS[a] + WIDE_COLS[b]] = 1.0
    for a in range(5):
        for b in range(5):
            P[49 + 5 * a + b, 8 * i5[a] + i5[b]] = 1.0
    return P.to(device)


def _assemble(setup: _Setup, T64: np.ndarray, H_loc: torch.Tensor, g_loc: torch.Tensor) -> System:
    """Global normal equations (float64) at the poses ``T64`` from the local edge blocks."""
    adj = torch.from_numpy(posemath.inverse_adjoints(T64)).to(H_loc.device)[setup.prob.layout.ii]  # [E, 7, 7]
    return assemble(setup.pattern, adj, H_loc, g_loc)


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
    prob: Problem
    program: RowProgram
    scatter: torch.Tensor  # [74, 64] row Grams -> [8, 8] edge block
    ii_np: np.ndarray  # [E] measuring keyframe per directed edge
    jj_np: np.ndarray  # [E] predicting keyframe
    pattern: Pattern
    fixed: list[int]
    free: list[int]
    var_of: torch.Tensor
    corr: Correspondences  # the solved correspondences (after ``max_pixels_per_edge`` subsampling)


def _setup(poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
           config: SolverConfig, intrinsics: Intrinsics | None, fixed_ids: Sequence[int] | None = None) -> _Setup:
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
    if fixed_ids is None:
        fixed, free = nodes[: config.n_fixed], nodes[config.n_fixed:]
    else:
        held = {int(v) for v in fixed_ids}
        fixed, free = [v for v in nodes if v in held], [v for v in nodes if v not in held]
        if nodes and not fixed:
            raise BackendError("solve: none of the keyframes in fixed= is joined by an edge, so nothing fixes the "
                               "gauge; hold at least one keyframe of the graph fixed")
    var_of = torch.full((n,), -1, dtype=torch.long)
    if free:
        var_of[torch.tensor(free)] = torch.arange(len(free))
    pts = points.to(device=dev, dtype=dtype)
    K = intrinsics if config.use_calib else None
    uv = None
    if K is not None:
        pts = constrain_to_rays(pts, K)
        uv = pixel_grid(width=K.width, height=K.height, dtype=dtype, device=dev)
    cs = subsample(corr, max_per_edge=config.max_pixels_per_edge)
    chunk = config.chunk_pixels_for(dev)
    key = ("layout", hw, config.segment_pixels, chunk, dtype, str(dev))
    lay = cs.cache.get(key)
    if lay is None:
        lay = build_layout(cs, hw, segment=config.segment_pixels, chunk_pixels=chunk, dtype=dtype, device=dev)
        cs.cache.clear()  # one layout per correspondence set
        cs.cache[key] = lay
    mode = mode_of(config, K is not None)
    prob = Problem(points=pts.reshape(-1, 3), conf=conf.to(device=dev, dtype=dtype).reshape(-1), layout=lay,
                   mode=mode, K=K, uv=uv)
    cache = static_bytes(lay, mode) <= config.cache_bytes
    key = program_key(mode, config, K, dtype, dev, cache)
    program = cs.cache.get(key)  # beside the layout, not in it: the program refers to the layout (no cycle)
    if program is None:
        program = RowProgram(lay, mode, config, K, dtype=dtype, device=dev, cache=cache)
        cs.cache[key] = program
    program.load(prob, config)
    return _Setup(prob=prob, program=program, scatter=_scatter_matrix(mode.narrow_cols, dev),
                  ii_np=to_numpy(lay.ii), jj_np=to_numpy(lay.jj),
                  pattern=build_pattern(lay.ii, lay.jj, var_of.to(dev), len(free)),
                  fixed=fixed, free=free, var_of=var_of.to(dev), corr=cs)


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
              config: SolverConfig | None = None, intrinsics: Intrinsics | None = None,
              fixed: Sequence[int] | None = None) -> Linearisation:
    """Normal equations of the global problem at ``poses`` (the inner step of :func:`solve`; ``fixed`` as there)."""
    config = config or SolverConfig()
    st = _setup(poses, points, conf, corr, config, intrinsics, fixed)
    try:
        T64 = to_numpy(poses.detach().cpu().double())
        H_loc, g_loc, cost = _edge_blocks(st, T64, poses.dtype)
        system = _assemble(st, T64, H_loc, g_loc)
        return Linearisation(H=system.dense(), g=system.g, cost=cost, free=st.free)
    finally:
        st.program.unload()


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
        pts = constrain_to_rays(pts, K)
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
    uv = pixel_grid(width=K.width, height=K.height, dtype=dtype, device=dev)[m]
    return calib_residuals(P, uv, Xi[..., 2], q, K=K, sigma_pixel=config.sigma_pixel, sigma_depth=config.sigma_depth,
                           pixel_border=config.pixel_border, depth_eps=config.depth_eps)


def cached_bytes(corr: Correspondences) -> int:
    """Bytes of the tensors the solver keeps cached on ``corr`` (row layout, gather indices, bound buffers and the
    last solve's gathered data); they are freed with ``corr`` when the graph hands out a new one."""
    seen: dict[int, int] = {}
    for held in corr.cache.values():
        for t in held.tensors():
            st = t.untyped_storage()
            seen[st.data_ptr()] = st.nbytes()
    return sum(seen.values())


class HuberCost:
    """The Huber cost ``sum rho(sqrt_info·e)`` of a solve's correspondences at any poses: the objective whose
    gradient the IRLS normal equations hold (``rho(x) = x²/2`` for ``|x| <= k``, else ``k|x| - k²/2``; the IRLS
    value ``0.5·sum w·e²`` is not it: on the outliers its gradient is half the step's).

    The residuals are those of :func:`ray_residuals` / :func:`calib_residuals` (a test holds the two equal). What
    does not depend on the poses is prepared once, per directed edge padded to the longest edge (``[E, L]``): the
    predicting points (constrained to their rays in calibrated mode), the measured unit rays and distances (ray
    mode) or pixels and log-depths (calibrated), the sqrt-information; a call is one batched matrix product per
    edge's points and a few element-wise passes, summed in float64.
    """

    def __init__(self, *, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences, config: SolverConfig,
                 intrinsics: Intrinsics | None, dtype: torch.dtype, device: torch.device) -> None:
        self.config, self.K = config, intrinsics if config.use_calib else None
        self.dtype, self.device = dtype, device
        hw = points.shape[1]
        pts = points.to(device=device, dtype=dtype)
        if self.K is not None:
            pts = constrain_to_rays(pts, self.K)
        pts = pts.reshape(-1, 3)
        cf = conf.to(device=device, dtype=dtype).reshape(-1)
        self.ii, self.jj = corr.ii.to(device), corr.jj.to(device)
        counts = (corr.offsets[1:] - corr.offsets[:-1]).to(device)
        E, L = int(counts.numel()), int(counts.max()) if counts.numel() else 0
        edge = corr.edge_of().to(device)
        slot = torch.arange(edge.numel(), device=device) - corr.offsets[:-1].to(device)[edge]
        k, m = corr.k.to(device).long(), corr.m.to(device).long()
        fj, fi = self.jj[edge] * hw + k, self.ii[edge] * hw + m
        q = corr.q.to(device=device, dtype=dtype)
        if config.C_conf > 0:
            q = torch.where((cf[fi] > config.C_conf) & (cf[fj] > config.C_conf), q, torch.zeros_like(q))
        Xi = pts[fi]

        def padded(v: torch.Tensor) -> torch.Tensor:
            out = torch.zeros((E, L, *v.shape[1:]), dtype=v.dtype, device=device)
            out[edge, slot] = v
            return out

        self.Xj = padded(pts[fj])  # [E, L, 3]
        sq = torch.sqrt(torch.clamp(q, min=0.0))
        if self.K is None:
            di = Xi.norm(dim=-1)
            self.meas_ok = padded((di > 0) & (q > 0))
            di_safe = torch.where(di > 0, di, torch.ones_like(di))
            self.ray_i = padded(Xi / di_safe[:, None])
            self.dist_i = padded(di)
            self.s_ray, self.s_dist = padded(sq / config.sigma_ray), padded(sq / config.sigma_dist)
        else:
            uv = pixel_grid(width=self.K.width, height=self.K.height, dtype=dtype, device=device)[m]
            zi = Xi[:, 2]
            self.meas_ok = padded((zi > config.depth_eps) & (q > 0))
            self.uv_i = padded(uv)
            self.logz_i = padded(torch.log(torch.where(zi > config.depth_eps, zi, torch.ones_like(zi))))
            self.s_pix, self.s_depth = padded(sq / config.sigma_pixel), padded(sq / config.sigma_depth)

    def __call__(self, poses: torch.Tensor | np.ndarray) -> float:
        """The cost at ``poses [N, 8]`` (``T_world_cam``; a NumPy array is taken as float64 poses)."""
        T = torch.as_tensor(poses).to(device=self.device, dtype=self.dtype)
        M = sim3.to_matrix(sim3.relative(T[self.ii], T[self.jj]))  # [E, 4, 4]: s·R | t
        P = torch.baddbmm(M[:, None, :3, 3], self.Xj, M[:, :3, :3].transpose(1, 2))  # [E, L, 3]
        cfg, k = self.config, self.config.huber

        def rho(x: torch.Tensor) -> torch.Tensor:
            x = x.abs()
            return torch.where(x <= k, 0.5 * x * x, k * x - 0.5 * k * k)

        if self.K is None:
            d = P.norm(dim=-1)
            ok = self.meas_ok & (d > 0)
            d_safe = torch.where(ok, d, torch.ones_like(d))
            e_ray = P / d_safe[..., None] - self.ray_i
            cost = rho(e_ray * (self.s_ray * ok)[..., None]).sum(dtype=torch.float64)
            cost = cost + rho((d - self.dist_i) * self.s_dist * ok).sum(dtype=torch.float64)
            return float(cost)
        K = self.K
        x, y, z = P.unbind(-1)
        ok = self.meas_ok & (z > cfg.depth_eps)
        z_safe = torch.where(ok, z, torch.ones_like(z))
        u = K.fx * x / z_safe + K.cx
        v = K.fy * y / z_safe + K.cy
        b = cfg.pixel_border
        ok = ok & (u > b) & (u < K.width - 1 - b) & (v > b) & (v < K.height - 1 - b)
        sp = self.s_pix * ok
        cost = rho((u - self.uv_i[..., 0]) * sp).sum(dtype=torch.float64)
        cost = cost + rho((v - self.uv_i[..., 1]) * sp).sum(dtype=torch.float64)
        cost = cost + rho((torch.log(z_safe) - self.logz_i) * self.s_depth * ok).sum(dtype=torch.float64)
        return float(cost)


def robust_cost(*, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
                config: SolverConfig, intrinsics: Intrinsics | None = None) -> float:
    """The Huber cost (:class:`HuberCost`) of ``corr`` at ``poses``, in the dtype and on the device of ``poses``."""
    return HuberCost(points=points, conf=conf, corr=corr, config=config, intrinsics=intrinsics, dtype=poses.dtype,
                     device=poses.device)(poses)


def _levenberg_marquardt(st: _Setup, T64: np.ndarray, config: SolverConfig, dtype: torch.dtype,
                         cost_at: Callable[[np.ndarray], float], costs: list[float], steps: list[float]
                         ) -> np.ndarray:
    """``config.max_iters`` Gauss-Newton steps with Marquardt's safeguard (``SolverConfig.step_control``).

    The first try is the undamped Gauss-Newton step (damping 0 while steps are accepted, so a problem that
    Gauss-Newton solves gets its steps); a step that raises the Huber cost ``cost_at`` (:class:`HuberCost`) is refused
    and the damping ``lam · diag(H)`` raised (``lm_lambda`` first, then x10); an accepted step divides it by 10
    (below ``lm_lambda`` it drops to 0). Every try counts in ``max_iters``. Appends the cost of the start and of
    every accepted point to ``costs`` and the norm of every tried step to ``steps``; returns the poses.
    """
    free = np.asarray(st.free)
    H_loc, g_loc, _ = _edge_blocks(st, T64, dtype)
    system = _assemble(st, T64, H_loc, g_loc)
    cost = cost_at(T64)
    costs.append(cost)
    lam = 0.0
    for _ in range(config.max_iters):
        delta = to_numpy(solve_step(system.damped(lam) if lam > 0 else system, dense_max=config.dense_solve_max))
        steps.append(float(np.linalg.norm(delta)))
        if steps[-1] < config.delta_norm:
            break
        cand = T64.copy()
        cand[free] = posemath.retract(T64[free], delta.reshape(-1, 7))
        cost_c = cost_at(cand)
        if np.isfinite(cost_c) and cost_c <= cost:
            T64, cost = cand, cost_c
            costs.append(cost)
            H_loc, g_loc, _ = _edge_blocks(st, T64, dtype)
            system = _assemble(st, T64, H_loc, g_loc)
            lam = lam * 0.1 if lam * 0.1 >= config.lm_lambda else 0.0
        else:
            lam = config.lm_lambda if lam == 0.0 else lam * 10.0
    return T64


def solve(*, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, corr: Correspondences,
          config: SolverConfig | None = None, intrinsics: Intrinsics | None = None,
          fixed: Sequence[int] | None = None) -> SolveResult:
    """Optimise the poses of every keyframe touched by ``corr`` (see the module docstring for shapes).

    ``intrinsics`` (of the ``W x H`` network image, ``W·H = HW``) is required when ``config.use_calib``. Computation
    runs in the dtype and on the device of ``poses``; the normal equations are solved in float64.
    ``fixed``: the keyframe ids held fixed (their rows are used, their poses not updated; at least one must be
    touched by ``corr``, it fixes the gauge); None holds the ``config.n_fixed`` smallest ids touched by ``corr``
    (the windowed backend passes the keyframes outside its window here, :mod:`backend.window`).
    """
    config = config or SolverConfig()
    st = _setup(poses, points, conf, corr, config, intrinsics, fixed)
    try:
        return _solve(st, poses, points, conf, config, intrinsics)
    finally:
        st.program.unload()  # the cached program keeps its rows, not this solve's maps (a copy when calibrated)


def _solve(st: _Setup, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor, config: SolverConfig,
           intrinsics: Intrinsics | None) -> SolveResult:
    if not st.free:
        return SolveResult(poses=poses.clone(), n_iters=0, costs=[], step_norms=[], fixed=st.fixed, optimised=[])
    # The poses live in float64 NumPy during the solve (the per-iteration pose arithmetic is :mod:`posemath`).
    T64 = to_numpy(poses.detach().cpu().double()).copy()
    free = np.asarray(st.free)
    costs: list[float] = []
    steps: list[float] = []
    if config.step_control == "gauss-newton":
        for _ in range(config.max_iters):
            H_loc, g_loc, cost = _edge_blocks(st, T64, poses.dtype)
            system = _assemble(st, T64, H_loc, g_loc)
            delta = to_numpy(solve_step(system, dense_max=config.dense_solve_max))
            costs.append(cost)
            steps.append(float(np.linalg.norm(delta)))
            T64[free] = posemath.retract(T64[free], delta.reshape(-1, 7))
            if steps[-1] < config.delta_norm:
                break
    else:
        cost_at = HuberCost(points=points, conf=conf, corr=st.corr, config=config, intrinsics=intrinsics,
                            dtype=poses.dtype, device=poses.device)
        T64 = _levenberg_marquardt(st, T64, config, poses.dtype, cost_at, costs, steps)
    T = poses.clone()
    T[torch.as_tensor(free, device=poses.device)] = torch.from_numpy(T64[free]).to(device=poses.device,
                                                                                   dtype=poses.dtype)
    return SolveResult(poses=T, n_iters=len(steps), costs=costs, step_norms=steps, fixed=st.fixed,
                       optimised=st.free)
