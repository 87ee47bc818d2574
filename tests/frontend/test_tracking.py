"""Sim(3) tracking by Gauss-Newton with Huber IRLS: accuracy, Jacobians, convergence and failure reporting."""

from __future__ import annotations

import math

import pytest
import torch

from frontend.config import TrackingConfig
from frontend.errors import FrontendError
from frontend.synthetic import camera_points, default_intrinsics, render_depth
from frontend.tracking import (
    TrackStatus,
    huber_weight,
    optimize_sim3,
    pixel_logdepth_residuals,
    ray_dist_residuals,
)
from geometry import sim3
from geometry.rays import backproject_depth, constrain_to_rays

W, H = 96, 72
D = torch.float64


def _rot_err_deg(A: torch.Tensor, B: torch.Tensor) -> float:
    E = sim3.compose(sim3.inverse(A), B)
    return 2 * math.degrees(math.asin(min(1.0, float(E[3:6].norm()))))


def _problem(noise: float, *, scale: float = 1.3, seed: int = 0):
    """Keyframe at the origin; frame at a known pose; frame map at a different scale (Sim(3) with s = scale)."""
    K = default_intrinsics(W, H)
    Tk = sim3.identity(dtype=D)
    Tf = sim3.exp(torch.tensor([0.06, -0.03, 0.02, 0.02, 0.03, -0.01, 0.0], dtype=D))
    Xk = camera_points(K, Tk)
    T_true = sim3.relative(Tk, Tf).clone()
    T_true[7] = scale
    Xf = sim3.act(sim3.inverse(T_true), Xk)  # the frame point of each keyframe pixel, in frame coords
    g = torch.Generator().manual_seed(seed)
    Xfn = (Xf + noise * torch.randn(Xf.shape, generator=g, dtype=D)).float()
    Xkn = (Xk + noise * torch.randn(Xk.shape, generator=g, dtype=D)).float()
    return K, T_true, Xfn, Xkn


def test_ray_mode_recovers_sim3_at_1mm_noise():
    K, T_true, Xf, Xk = _problem(0.001)
    N = Xf.shape[0]
    r = optimize_sim3(Xf, Xk, torch.full((N,), 4.0), torch.ones(N, dtype=torch.bool), sim3.identity(dtype=D))
    assert r.status is TrackStatus.OK and r.converged and r.iters < 50
    assert _rot_err_deg(r.T, T_true) < 0.1
    assert float((r.T[:3] - T_true[:3]).norm()) < 1e-3
    assert abs(float(r.T[7]) - 1.3) < 1e-3


def test_calib_mode_recovers_sim3_at_1mm_noise():
    """Calibrated mode: pixel + log-depth residuals need each keyframe point on its own pixel's ray."""
    K = default_intrinsics(W, H)
    Tk = sim3.identity(dtype=D)
    Tf = sim3.exp(torch.tensor([0.06, -0.03, 0.02, 0.02, 0.03, -0.01, 0.0], dtype=D))
    g = torch.Generator().manual_seed(1)
    dk = render_depth(K, Tk)
    Xk = backproject_depth(dk + 0.001 * torch.randn(dk.shape, generator=g, dtype=D), K)
    T_true = sim3.relative(Tk, Tf).clone()
    T_true[7] = 0.8
    Xf = sim3.act(sim3.inverse(T_true), backproject_depth(dk, K))
    Xf = Xf + 0.001 * torch.randn(Xf.shape, generator=g, dtype=D)
    N = Xf.shape[0]
    r = optimize_sim3(Xf.float(), constrain_to_rays(Xk, K).float(), torch.full((N,), 4.0),
                      torch.ones(N, dtype=torch.bool), sim3.identity(dtype=D), mode="calib", K=K)
    assert r.status is TrackStatus.OK and r.converged
    assert _rot_err_deg(r.T, T_true) < 0.1
    assert float((r.T[:3] - T_true[:3]).norm()) < 1e-3
    assert abs(float(r.T[7]) - 0.8) < 1e-3


def test_outliers_are_down_weighted():
    K, T_true, Xf, Xk = _problem(0.001)
    N = Xf.shape[0]
    g = torch.Generator().manual_seed(5)
    bad = torch.rand(N, generator=g) < 0.1
    Xf = torch.where(bad[:, None], Xf + 0.3 * torch.randn(Xf.shape, generator=g), Xf)
    r = optimize_sim3(Xf, Xk, torch.full((N,), 4.0), torch.ones(N, dtype=torch.bool), sim3.identity(dtype=D))
    assert r.status.ok
    assert _rot_err_deg(r.T, T_true) < 0.2
    assert float((r.T[:3] - T_true[:3]).norm()) < 3e-3


def _fd_jacobian(fun, T: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    cols = []
    for k in range(7):
        d = torch.zeros(7, dtype=D)
        d[k] = eps
        cols.append((fun(sim3.retract(T, d)) - fun(sim3.retract(T, -d))) / (2 * eps))
    return torch.stack(cols, dim=-1)  # [R, N, 7]


def test_ray_jacobian_matches_finite_differences():
    g = torch.Generator().manual_seed(2)
    Xf = torch.randn(10, 3, generator=g, dtype=D) + torch.tensor([0, 0, 3.0], dtype=D)
    Xk = torch.randn(10, 3, generator=g, dtype=D) + torch.tensor([0, 0, 3.0], dtype=D)
    T = sim3.exp(torch.tensor([0.1, 0.0, -0.1, 0.05, -0.02, 0.03, 0.1], dtype=D))
    _, J = ray_dist_residuals(T, Xf, Xk)
    num = _fd_jacobian(lambda TT: ray_dist_residuals(TT, Xf, Xk)[0], T)
    torch.testing.assert_close(J.permute(0, 2, 1), num, atol=1e-6, rtol=1e-6)


def test_pixel_jacobian_matches_finite_differences():
    K = default_intrinsics(W, H)
    g = torch.Generator().manual_seed(3)
    Xf = torch.randn(12, 3, generator=g, dtype=D) * 0.3 + torch.tensor([0, 0, 2.0], dtype=D)
    meas = torch.randn(12, 3, generator=g, dtype=D)
    T = sim3.exp(torch.tensor([0.02, 0.01, -0.05, 0.05, -0.02, 0.03, 0.1], dtype=D))

    def res(TT):
        return pixel_logdepth_residuals(TT, Xf, meas, K, depth_eps=1e-6, pixel_border=-1000)[0]

    _, J, valid = pixel_logdepth_residuals(T, Xf, meas, K, depth_eps=1e-6, pixel_border=-1000)
    assert valid.all()
    torch.testing.assert_close(J.permute(0, 2, 1), _fd_jacobian(res, T), atol=1e-4, rtol=1e-6)


def test_pixel_residuals_invalid_projection_is_zero():
    K = default_intrinsics(W, H)
    Xf = torch.tensor([[0.0, 0.0, -1.0], [100.0, 0.0, 1.0], [0.0, 0.0, 2.0]], dtype=D)
    r, J, valid = pixel_logdepth_residuals(sim3.identity(dtype=D), Xf, torch.zeros(3, 3, dtype=D), K,
                                           depth_eps=1e-6, pixel_border=-10)
    assert valid.tolist() == [False, False, True]
    assert torch.all(r[:, :2] == 0) and torch.all(J[..., :2] == 0)
    assert torch.isfinite(r).all() and torch.isfinite(J).all()


def test_huber_weight():
    x = torch.tensor([0.0, 1.0, -1.345, 2.69, -13.45])
    torch.testing.assert_close(huber_weight(x, 1.345), torch.tensor([1.0, 1.0, 1.0, 0.5, 0.1]))


def test_too_few_matches_reports_status():
    K, T_true, Xf, Xk = _problem(0.0)
    N = Xf.shape[0]
    valid = torch.zeros(N, dtype=torch.bool)
    valid[: int(0.04 * N)] = True
    T0 = sim3.identity(dtype=D)
    r = optimize_sim3(Xf, Xk, torch.full((N,), 4.0), valid, T0)
    assert r.status is TrackStatus.TOO_FEW_MATCHES and not r.status.ok
    assert torch.equal(r.T, T0)


def test_singular_system_reports_status():
    """All information zero (Q = 0 everywhere) gives H = 0: reported as SINGULAR, never raised."""
    K, T_true, Xf, Xk = _problem(0.0)
    N = Xf.shape[0]
    r = optimize_sim3(Xf, Xk, torch.zeros(N), torch.ones(N, dtype=torch.bool), sim3.identity(dtype=D))
    assert r.status is TrackStatus.SINGULAR
    # Degenerate geometry: every point identical (rank-deficient), also SINGULAR.
    same = torch.ones(N, 3)
    r = optimize_sim3(same, same, torch.full((N,), 4.0), torch.ones(N, dtype=torch.bool), sim3.identity(dtype=D))
    assert r.status is TrackStatus.SINGULAR


def test_max_iters_is_respected():
    K, T_true, Xf, Xk = _problem(0.001)
    N = Xf.shape[0]
    cfg = TrackingConfig(max_iters=1, delta_norm=0.0, rel_error=0.0)
    r = optimize_sim3(Xf, Xk, torch.full((N,), 4.0), torch.ones(N, dtype=torch.bool), sim3.identity(dtype=D),
                      config=cfg)
    assert r.iters == 1 and not r.converged and r.status.ok


def test_bad_input_raises():
    with pytest.raises(FrontendError, match="Xf and Xk"):
        optimize_sim3(torch.zeros(5, 3), torch.zeros(4, 3), torch.ones(5), torch.ones(5, dtype=torch.bool),
                      sim3.identity())
    with pytest.raises(FrontendError, match="calib mode needs"):
        optimize_sim3(torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(5), torch.ones(5, dtype=torch.bool),
                      sim3.identity(), mode="calib")
    with pytest.raises(FrontendError, match="filtering_mode"):
        TrackingConfig(filtering_mode="median")  # type: ignore[arg-type]


def test_subsampled_residuals_still_recover_sim3_and_equal_masking():
    """``sample`` (TrackingConfig.subsample) = the same problem with the other pixels' information set to zero; the
    failure test still counts every valid pixel."""
    from frontend.tracking import subsample_mask

    K, T_true, Xf, Xk = _problem(0.001)
    N = Xf.shape[0]
    Q, ok = torch.full((N,), 4.0), torch.ones(N, dtype=torch.bool)
    mask = subsample_mask(H, W, 2)
    assert int(mask.sum()) == (H // 2) * (W // 2) and bool(mask[0]) and not bool(mask[1])
    r = optimize_sim3(Xf, Xk, Q, ok, sim3.identity(dtype=D), sample=mask)
    assert r.status is TrackStatus.OK and r.valid_frac == 1.0
    assert _rot_err_deg(r.T, T_true) < 0.1 and float((r.T[:3] - T_true[:3]).norm()) < 1e-3
    masked = optimize_sim3(Xf, Xk, Q * mask, ok, sim3.identity(dtype=D))
    torch.testing.assert_close(r.T, masked.T, rtol=0, atol=1e-12)
    # 1 pixel in 16 usable: a 4x subsample of a 10% valid map would fail the 5% test if it saw only the sample
    few = torch.zeros(N, dtype=torch.bool)
    few[::10] = True
    cfg = TrackingConfig(min_match_frac=0.05)
    assert optimize_sim3(Xf, Xk, Q, few, sim3.identity(dtype=D), config=cfg,
                         sample=subsample_mask(H, W, 4)).status is not TrackStatus.TOO_FEW_MATCHES
    with pytest.raises(FrontendError, match="sample"):
        optimize_sim3(Xf, Xk, Q, ok, sim3.identity(dtype=D), sample=mask[:-1])
