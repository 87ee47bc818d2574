"""Relative Sim(3) tracking by Gauss-Newton with Huber IRLS (mast3r_slam.md §6).

We estimate ``T = T_kf_frame`` (maps frame-camera points into the keyframe camera, 7 DoF incl. scale) from matched
points: for every keyframe pixel ``n``, ``Xf[n]`` is the frame point matched to it (frame coordinates) and ``Xk[n]``
the keyframe's own point (keyframe coordinates). Two residual modes:

* ``ray`` (uncalibrated): ``r = (Xk/|Xk|, |Xk|) - (P/|P|, |P|)`` with ``P = T·Xf``; sqrt-information
  ``√Q/σ_ray`` (3 ray rows) and ``√Q/σ_dist`` (distance row).
* ``calib`` (calibrated): ``r = (u_n, v_n, log z_k) - (fx x/z + cx, fy y/z + cy, log z)``; sqrt-information
  ``√Q/σ_pixel`` and ``√Q/σ_depth``; projections may fall ``-pixel_border`` pixels outside the image.

Each iteration whitens the residuals, applies Huber weights, solves the 7x7 normal equations by Cholesky and applies
the left retraction ``T <- Exp(τ)·T``. Failures (too few usable matches, a singular system) are reported as a
:class:`TrackStatus`, never raised, so that the caller can ask for relocalisation.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import torch

from frontend.config import TrackingConfig
from frontend.errors import FrontendError
from frontend.kernels import select
from geometry import sim3
from geometry.camera import Intrinsics
from geometry.projection import project
from geometry.rays import pixel_grid, safe_normalize
from geometry.robust import huber_weight

__all__ = [
    "GNResult",
    "TrackStatus",
    "huber_weight",
    "optimize_sim3",
    "ray_dist_residuals",
    "pixel_logdepth_residuals",
    "subsample_mask",
]


class TrackStatus(enum.Enum):
    """Outcome of one tracking attempt."""

    OK = "ok"
    """Converged (or ran all iterations) with a positive-definite system at every step."""
    TOO_FEW_MATCHES = "too_few_matches"
    """Fewer than ``min_match_frac`` of the keyframe pixels were usable: relocalise."""
    SINGULAR = "singular"
    """The normal equations were not positive definite (e.g. all weights zero): relocalise."""

    @property
    def ok(self) -> bool:
        """True for :attr:`OK`."""
        return self is TrackStatus.OK


@dataclass
class GNResult:
    """Result of :func:`optimize_sim3`."""

    T: torch.Tensor
    """``[8]`` float64: the estimate ``T_kf_frame`` (the initial guess when the status is not OK)."""
    status: TrackStatus
    """OK, or why tracking failed."""
    iters: int
    """Gauss-Newton iterations run."""
    converged: bool
    """True if a convergence test fired before ``max_iters``."""
    cost: float
    """``½ Σ`` robust whitened squared residuals at the last linearisation point."""
    valid_frac: float
    """Fraction of keyframe pixels that passed the match / confidence gates."""


def ray_dist_residuals(T: torch.Tensor, Xf: torch.Tensor, Xk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray + distance residuals ``[4, N]`` and Jacobians ``[4, 7, N]`` w.r.t. a left perturbation of ``T``.

    Structure-of-arrays layout (pixels last) so that every entry is one contiguous vector op. ``T [8]``,
    ``Xf [N, 3]`` frame points, ``Xk [N, 3]`` keyframe points (the measurements). ``r = z - h(T·Xf)`` so
    ``J = -∂h/∂ξ`` with ray rows ``[(I - r̂r̂ᵀ)/|P| | -[r̂]x | 0]`` and distance row ``[r̂ᵀ | 0 | |P|]``.
    """
    P = sim3.act(T.to(device=Xf.device, dtype=Xf.dtype), Xf)
    rp, dp = safe_normalize(P)
    rk, dk = safe_normalize(Xk)
    r = torch.cat([(rk - rp).T, (dk - dp)[None]], dim=0)
    inv_d = torch.where(dp > 0, 1.0 / torch.where(dp > 0, dp, torch.ones_like(dp)), torch.zeros_like(dp))
    rx, ry, rz = rp.unbind(-1)
    o = torch.zeros_like(dp)
    ax, ay, az = rx * inv_d, ry * inv_d, rz * inv_d
    # -(I - r r^T)/d  and  -(-[r]x) = [r]x
    rows = [
        [rx * ax - inv_d, rx * ay, rx * az, o, -rz, ry, o],
        [ry * ax, ry * ay - inv_d, ry * az, rz, o, -rx, o],
        [rz * ax, rz * ay, rz * az - inv_d, -ry, rx, o, o],
        [-rx, -ry, -rz, o, o, o, -dp],
    ]
    J = torch.stack([torch.stack(row) for row in rows])
    return r, J


def pixel_logdepth_residuals(T: torch.Tensor, Xf: torch.Tensor, meas: torch.Tensor, K: Intrinsics, *,
                             depth_eps: float, pixel_border: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel + log-depth residuals ``[3, N]``, Jacobians ``[3, 7, N]`` and projection validity ``[N]``.

    ``meas [N, 3]`` = keyframe pixel ``(u, v)`` and ``log z_k``. ``r = meas - h(T·Xf)``, ``J = -∂h/∂ξ`` with
    (x̄ = x/z, ȳ = y/z) u: ``[fx/z, 0, -fx x̄/z, -fx x̄ȳ, fx(1+x̄²), -fx ȳ, 0]``, v: ``[0, fy/z, -fy ȳ/z,
    -fy(1+ȳ²), fy x̄ȳ, fy x̄, 0]``, log z: ``[0, 0, 1/z, ȳ, -x̄, 0, 1]``. Invalid projections (z <= eps, or more than
    ``-pixel_border`` pixels outside the image) get zero residual and Jacobian.
    """
    P = sim3.act(T.to(device=Xf.device, dtype=Xf.dtype), Xf)
    uv, zvalid = project(P, K, depth_eps=depth_eps)
    b = pixel_border
    valid = (zvalid & (uv[:, 0] > b) & (uv[:, 0] < K.width - 1 - b) & (uv[:, 1] > b)
             & (uv[:, 1] < K.height - 1 - b))
    z = torch.where(zvalid, P[:, 2], torch.ones_like(P[:, 2]))
    h = torch.cat([uv, torch.log(z)[:, None]], dim=-1)
    r = torch.where(valid[:, None], meas - h, torch.zeros_like(h)).T
    vm = valid.to(P.dtype)
    iz = vm / z
    xb, yb = P[:, 0] * iz, P[:, 1] * iz
    o = torch.zeros_like(iz)
    fx, fy = K.fx, K.fy
    rows = [
        [fx * iz, o, -fx * xb * iz, -fx * xb * yb, fx * (vm + xb * xb), -fx * yb, o],
        [o, fy * iz, -fy * yb * iz, -fy * (vm + yb * yb), fy * xb * yb, fy * xb, o],
        [o, o, iz, yb, -xb, o, vm],
    ]
    J = -torch.stack([torch.stack(row) for row in rows])
    return r, J, valid


def _ray_dist_system(T: torch.Tensor, XfT: torch.Tensor, rk: torch.Tensor, dk: torch.Tensor, J: torch.Tensor
                     ) -> torch.Tensor:
    """:func:`ray_dist_residuals` in the channel-major layout of the fast Gauss-Newton step; fills ``J`` in place.

    ``XfT [3, N]`` frame points, ``rk [3, N]`` / ``dk [N]`` the keyframe rays and distances (constant over the
    iterations), ``J [7, 4, N]`` (parameter, residual row, pixel) whose structurally zero entries are already zero.
    Returns the residuals ``r [4, N]``. Same entries as :func:`ray_dist_residuals` (``J`` transposed) up to float
    round-off in ``T·Xf`` (one ``addmm``).
    """
    Tf = T.to(device=XfT.device, dtype=XfT.dtype)
    sR = sim3.quat_to_rotmat(Tf[3:7]) * Tf[7]
    P = torch.addmm(Tf[:3, None], sR, XfT)  # [3, N]
    p0, p1, p2 = P[0], P[1], P[2]
    dp = torch.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
    ok = dp > 1e-12
    rp = select(ok[None].expand_as(P), P / select(ok, dp, 1.0)[None], 0.0)
    pos = dp > 0
    inv_d = select(pos, 1.0 / select(pos, dp, 1.0), 0.0)
    r = torch.empty((4, P.shape[1]), dtype=P.dtype, device=P.device)
    torch.sub(rk, rp, out=r[:3])
    torch.sub(dk, dp, out=r[3])
    rx, ry, rz = rp[0], rp[1], rp[2]
    a = rp * inv_d  # [3, N]: r_c / d
    for c in range(3):
        for i in range(3):
            torch.mul(rp[i], a[c], out=J[c, i])
        J[c, c].sub_(inv_d)
        torch.neg(rp[c], out=J[c, 3])
    J[4, 0].copy_(rz).neg_()
    J[5, 0].copy_(ry)
    J[3, 1].copy_(rz)
    J[5, 1].copy_(rx).neg_()
    J[3, 2].copy_(ry).neg_()
    J[4, 2].copy_(rx)
    torch.neg(dp, out=J[6, 3])
    return r


def _solve(H: torch.Tensor, g: torch.Tensor, cost: float) -> tuple[torch.Tensor | None, float]:
    L, info = torch.linalg.cholesky_ex(H.double())
    if int(info) != 0 or not math.isfinite(cost):
        return None, cost
    tau = torch.cholesky_solve(g.double()[:, None], L)[:, 0].cpu()  # poses live on the CPU in float64
    if not bool(torch.isfinite(tau).all()):
        return None, cost
    return tau, cost


def _gn_step_fast(r: torch.Tensor, J: torch.Tensor, sqrt_info: torch.Tensor, huber: float
                  ) -> tuple[torch.Tensor | None, float]:
    """:func:`_gn_step` on ``J [7, R, N]``: the weighted Jacobian is one ``[7, R·N]`` matrix, ``H = A Aᵀ`` one GEMM."""
    x = sqrt_info * r
    w = huber_weight(x, huber).sqrt_().mul_(sqrt_info)
    b = w * r
    A = (J * w).reshape(7, -1)
    bf = b.reshape(-1)
    H = A @ A.T
    g = -(A @ bf)
    cost = 0.5 * float(torch.dot(bf, bf))
    return _solve(H, g, cost)


def _gn_step(r: torch.Tensor, J: torch.Tensor, sqrt_info: torch.Tensor, huber: float
             ) -> tuple[torch.Tensor | None, float]:
    """One robust GN step on ``r [R, N]``, ``J [R, 7, N]``, ``sqrt_info [R, N]``: (τ [7] or None if singular, cost)."""
    x = sqrt_info * r
    w = sqrt_info * torch.sqrt(huber_weight(x, huber))
    A = J * w[:, None, :]
    b = w * r
    H = torch.bmm(A, A.transpose(1, 2)).sum(0)
    g = -torch.bmm(A, b[:, :, None]).sum(0)[:, 0]
    cost = 0.5 * float((b * b).sum())
    return _solve(H, g, cost)


def optimize_sim3(Xf: torch.Tensor, Xk: torch.Tensor, Q: torch.Tensor, valid: torch.Tensor, T_init: torch.Tensor, *,
                  config: TrackingConfig | None = None, mode: str = "ray", K: Intrinsics | None = None,
                  sample: torch.Tensor | None = None) -> GNResult:
    """Estimate ``T_kf_frame`` from matched points (see module docstring).

    ``Xf [N, 3]`` frame points matched to each keyframe pixel (frame coords), ``Xk [N, 3]`` keyframe points
    (keyframe coords; in ``calib`` mode both should already be ray-constrained and ``N = K.height·K.width``),
    ``Q [N]`` match qualities (information weights), ``valid [N]`` bool gate, ``T_init [8]`` initial guess.
    The normal equations are formed from a channel-major ``[7, R·N]`` weighted Jacobian with one GEMM (the
    straightforward per-row form, ``_optimize_sim3(..., fast=False)``, is kept as the tests' reference).
    ``sample [N]`` bool (optional) restricts the residuals to those pixels *after* the ``min_match_frac`` test on
    ``valid`` (see ``TrackingConfig.subsample`` and :func:`subsample_mask`).
    """
    return _optimize_sim3(Xf, Xk, Q, valid, T_init, config=config, mode=mode, K=K, fast=True, sample=sample)


def subsample_mask(height: int, width: int, step: int, *, device: torch.device | str | None = None) -> torch.Tensor:
    """``[H*W]`` bool: True on every ``step``-th row and column (``u % step == 0 and v % step == 0``)."""
    if step < 1:
        raise FrontendError(f"tracking: subsample step must be >= 1, got {step}")
    m = torch.zeros((height, width), dtype=torch.bool, device=device)
    m[::step, ::step] = True
    return m.reshape(-1)


def _optimize_sim3(Xf: torch.Tensor, Xk: torch.Tensor, Q: torch.Tensor, valid: torch.Tensor, T_init: torch.Tensor,
                   *, config: TrackingConfig | None, mode: str, K: Intrinsics | None, fast: bool,
                   sample: torch.Tensor | None = None) -> GNResult:
    """:func:`optimize_sim3`; ``fast=False`` runs the straightforward reference form of every iteration.

    ``Xf [N, 3]`` frame points matched to each keyframe pixel (frame coords), ``Xk [N, 3]`` keyframe points
    (keyframe coords; in ``calib`` mode both should already be ray-constrained and ``N = K.height·K.width``),
    ``Q [N]`` match qualities (information weights), ``valid [N]`` bool gate, ``T_init [8]`` initial guess.
    """
    cfg = config or TrackingConfig()
    if Xf.shape != Xk.shape or Xf.dim() != 2 or Xf.shape[-1] != 3:
        raise FrontendError(f"tracking: Xf and Xk must both be [N, 3], got {tuple(Xf.shape)} and {tuple(Xk.shape)}")
    N = Xf.shape[0]
    if Q.shape != (N,) or valid.shape != (N,):
        raise FrontendError(f"tracking: Q and valid must be [N] = [{N}], got {tuple(Q.shape)}, {tuple(valid.shape)}")
    if mode not in ("ray", "calib"):
        raise FrontendError(f"tracking: mode must be 'ray' or 'calib', got {mode!r}")
    if mode == "calib" and (K is None or K.width * K.height != N):
        raise FrontendError("tracking: calib mode needs intrinsics K of the keyframe image with K.width·K.height = N")
    T = T_init.to(torch.float64).clone()
    valid_frac = float(valid.float().mean()) if N else 0.0
    if N == 0 or valid_frac < cfg.min_match_frac:
        return GNResult(T=T, status=TrackStatus.TOO_FEW_MATCHES, iters=0, converged=False, cost=float("nan"),
                        valid_frac=valid_frac)
    if sample is not None:
        if sample.shape != (N,):
            raise FrontendError(f"tracking: sample must be [N] = [{N}], got {tuple(sample.shape)}")
        valid = valid & sample
    sq = torch.sqrt(torch.clamp(Q, min=0.0)) * valid.to(Q.dtype)
    if mode == "ray":
        sqrt_info = torch.stack([sq / cfg.sigma_ray] * 3 + [sq / cfg.sigma_dist])
        meas = None
    else:
        assert K is not None
        zk = Xk[:, 2]
        valid_meas = zk > cfg.depth_eps
        uv = pixel_grid(width=K.width, height=K.height, dtype=Xk.dtype, device=Xk.device)
        logz = torch.log(torch.where(valid_meas, zk, torch.ones_like(zk)))
        full = torch.cat([uv, logz[:, None]], dim=-1)
        meas = torch.where(valid_meas[:, None], full, torch.zeros_like(full))
        sq = sq * valid_meas.to(sq.dtype)
        base_info = torch.stack([sq / cfg.sigma_pixel] * 2 + [sq / cfg.sigma_depth])
    if fast:  # zero-information pixels add nothing to H, g or the cost: drop them once
        keep = sq > 0
        Xf, Xk = Xf[keep], Xk[keep]
        if mode == "ray":
            sqrt_info = sqrt_info[:, keep]
        else:
            meas, base_info = meas[keep], base_info[:, keep]
        N = Xf.shape[0]
    if fast and mode == "ray":
        XfT = Xf.T.contiguous()
        rk, dk = safe_normalize(Xk)
        rkT = rk.T.contiguous()
        J7 = torch.zeros((7, 4, N), dtype=Xf.dtype, device=Xf.device)
    old_cost = math.inf
    converged = False
    cost = math.nan
    it = 0
    for it in range(1, cfg.max_iters + 1):
        if mode == "ray" and fast:
            r = _ray_dist_system(T, XfT, rkT, dk, J7)
            tau, cost = _gn_step_fast(r, J7, sqrt_info, cfg.huber)
        elif mode == "ray":
            r, J = ray_dist_residuals(T, Xf, Xk)
            tau, cost = _gn_step(r, J, sqrt_info, cfg.huber)
        else:
            r, J, vproj = pixel_logdepth_residuals(T, Xf, meas, K, depth_eps=cfg.depth_eps,
                                                   pixel_border=cfg.pixel_border)
            sqrt_info = base_info * vproj[None].to(base_info.dtype)
            step = _gn_step_fast if fast else _gn_step
            tau, cost = step(r, J.transpose(0, 1) if fast else J, sqrt_info, cfg.huber)
        if tau is None:
            return GNResult(T=T_init.to(torch.float64).clone(), status=TrackStatus.SINGULAR, iters=it,
                            converged=False, cost=cost, valid_frac=valid_frac)
        T = sim3.retract(T, tau)
        rel = abs(old_cost - cost) / old_cost if math.isfinite(old_cost) and old_cost > 0 else math.nan
        if (not math.isnan(rel) and rel < cfg.rel_error) or float(tau.norm()) < cfg.delta_norm:
            converged = True
            break
        old_cost = cost
    return GNResult(T=sim3.normalize(T), status=TrackStatus.OK, iters=it, converged=converged, cost=cost,
                    valid_frac=valid_frac)
