"""The fast Gauss-Newton path of the tracker against the straightforward reference form (same results)."""

from __future__ import annotations

import pytest
import torch

from frontend.synthetic import camera_points, default_intrinsics, render_depth
from frontend.tracking import (
    TrackStatus,
    _gn_step,
    _gn_step_fast,
    _optimize_sim3,
    _ray_dist_system,
    huber_weight,
    ray_dist_residuals,
)
from geometry import sim3
from geometry.rays import backproject_depth, constrain_to_rays, safe_normalize

W, H = 64, 48
D = torch.float64


def _problem(noise: float, dtype: torch.dtype, seed: int = 0):
    K = default_intrinsics(W, H)
    Tk = sim3.identity(dtype=D)
    Tf = sim3.exp(torch.tensor([0.06, -0.03, 0.02, 0.02, 0.03, -0.01, 0.0], dtype=D))
    Xk = camera_points(K, Tk)
    T_true = sim3.relative(Tk, Tf).clone()
    T_true[7] = 1.3
    Xf = sim3.act(sim3.inverse(T_true), Xk)
    g = torch.Generator().manual_seed(seed)
    Xf = (Xf + noise * torch.randn(Xf.shape, generator=g, dtype=D)).to(dtype)
    Xk = (Xk + noise * torch.randn(Xk.shape, generator=g, dtype=D)).to(dtype)
    return K, Xf, Xk, g


def test_huber_weight_equals_where_form():
    x = torch.tensor([0.0, -0.5, 1.345, -1.345, 2.0, -30.0, float("inf"), float("nan")])
    k = 1.345
    a = x.abs()
    ref = torch.where(a < k, torch.ones_like(a), k / torch.where(a < k, torch.ones_like(a), a))
    out = huber_weight(x, k)
    assert torch.equal(out[:-1], ref[:-1]) and out[-1].isnan() and ref[-1].isnan()


def test_ray_system_equals_reference_residuals_and_jacobian():
    _, Xf, Xk, _ = _problem(0.01, D)
    Xf[:3] = 0.0  # zero points: no ray, zero inverse distance
    T = sim3.exp(torch.tensor([0.1, 0.0, -0.05, 0.1, -0.2, 0.05, 0.1], dtype=D))
    r_ref, J_ref = ray_dist_residuals(T, Xf, Xk)
    rk, dk = safe_normalize(Xk)
    J = torch.zeros(7, 4, Xf.shape[0], dtype=D)
    r = _ray_dist_system(T, Xf.T.contiguous(), rk.T.contiguous(), dk, J)
    torch.testing.assert_close(r, r_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(J, J_ref.transpose(0, 1), rtol=1e-12, atol=1e-12)
    # a second call into the same buffer overwrites every non-zero entry
    r2 = _ray_dist_system(sim3.identity(dtype=D), Xf.T.contiguous(), rk.T.contiguous(), dk, J)
    r2_ref, J2_ref = ray_dist_residuals(sim3.identity(dtype=D), Xf, Xk)
    torch.testing.assert_close(r2, r2_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(J, J2_ref.transpose(0, 1), rtol=1e-12, atol=1e-12)


def test_gn_step_fast_equals_reference():
    _, Xf, Xk, g = _problem(0.01, D)
    T = sim3.identity(dtype=D)
    r, J = ray_dist_residuals(T, Xf, Xk)
    sq = torch.rand(Xf.shape[0], generator=g, dtype=D) * 2
    info = torch.stack([sq / 0.003] * 3 + [sq / 10.0])
    tau_ref, cost_ref = _gn_step(r, J, info, 1.345)
    tau, cost = _gn_step_fast(r, J.transpose(0, 1).contiguous(), info, 1.345)
    torch.testing.assert_close(tau, tau_ref, rtol=1e-9, atol=1e-12)
    assert cost == pytest.approx(cost_ref, rel=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ray_mode_optimize_equals_reference(dtype):
    _, Xf, Xk, g = _problem(0.001, dtype)
    N = Xf.shape[0]
    Q = torch.rand(N, generator=g, dtype=dtype) * 4
    valid = torch.rand(N, generator=g) > 0.2
    Xf[torch.randperm(N, generator=g)[:50]] += 0.5  # outliers for the Huber weights
    args = (Xf, Xk, Q, valid, sim3.identity(dtype=D))
    fast = _optimize_sim3(*args, config=None, mode="ray", K=None, fast=True)
    ref = _optimize_sim3(*args, config=None, mode="ray", K=None, fast=False)
    assert fast.status is ref.status is TrackStatus.OK
    assert fast.iters == ref.iters and fast.converged == ref.converged
    torch.testing.assert_close(fast.T, ref.T, rtol=0, atol=1e-6 if dtype == torch.float32 else 1e-10)
    assert fast.cost == pytest.approx(ref.cost, rel=1e-4 if dtype == torch.float32 else 1e-9)
    assert fast.valid_frac == ref.valid_frac


def test_calib_mode_optimize_equals_reference():
    K = default_intrinsics(W, H)
    g = torch.Generator().manual_seed(1)
    dk = render_depth(K, sim3.identity(dtype=D))
    Xk = constrain_to_rays(backproject_depth(dk + 0.001 * torch.randn(dk.shape, generator=g, dtype=D), K), K)
    T_true = sim3.exp(torch.tensor([0.05, -0.02, 0.01, 0.02, 0.01, -0.01, -0.2], dtype=D))
    Xf = sim3.act(sim3.inverse(T_true), backproject_depth(dk, K)) + 0.001 * torch.randn(Xk.shape, generator=g,
                                                                                       dtype=D)
    N = Xf.shape[0]
    Q = torch.full((N,), 4.0, dtype=D)
    valid = torch.rand(N, generator=g) > 0.1
    args = (Xf, Xk, Q, valid, sim3.identity(dtype=D))
    fast = _optimize_sim3(*args, config=None, mode="calib", K=K, fast=True)
    ref = _optimize_sim3(*args, config=None, mode="calib", K=K, fast=False)
    assert fast.status is ref.status is TrackStatus.OK
    assert fast.iters == ref.iters
    torch.testing.assert_close(fast.T, ref.T, rtol=0, atol=1e-10)


def test_failures_equal_reference():
    _, Xf, Xk, _ = _problem(0.001, torch.float32)
    N = Xf.shape[0]
    ones = torch.ones(N, dtype=torch.bool)
    for Q, valid in [(torch.zeros(N), ones), (torch.full((N,), 4.0), torch.zeros(N, dtype=torch.bool))]:
        args = (Xf, Xk, Q, valid, sim3.identity(dtype=D))
        fast = _optimize_sim3(*args, config=None, mode="ray", K=None, fast=True)
        ref = _optimize_sim3(*args, config=None, mode="ray", K=None, fast=False)
        assert fast.status is ref.status and fast.status is not TrackStatus.OK
        assert torch.equal(fast.T, ref.T) and fast.iters == ref.iters
