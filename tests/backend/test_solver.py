"""Global Gauss-Newton: residuals against an independent 4x4 computation, derivatives, convergence, robustness."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from backend.config import SolverConfig
from backend.errors import BackendError
from backend.graph import KeyframeGraph, PairMatches
from backend.solver import linearise, residuals, solve
from geometry import sim3
from tests.backend.synthetic import perturb, ray_graph, rectified_graph


def _pose_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(sim3.log(sim3.relative(a, b)).abs().max())


def _independent_residuals(poses, points, corr, *, K=None):
    """Per-correspondence residuals with 4x4 matrices in numpy float64, one edge at a time."""
    M = sim3.to_matrix(poses.double()).numpy()
    pts = points.double().numpy()
    if K is not None:
        W = K.width
        H = K.height
        v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
        rays = np.stack([(u.ravel() - K.cx) / K.fx, (v.ravel() - K.cy) / K.fy, np.ones(W * H)], -1)
        pts = pts[..., 2:3] * rays[None]
    out = []
    for e in range(corr.n_edges):
        i, j = int(corr.ii[e]), int(corr.jj[e])
        a, b = int(corr.offsets[e]), int(corr.offsets[e + 1])
        k = corr.k[a:b].long().numpy()
        m = corr.m[a:b].long().numpy()
        T_ij = np.linalg.inv(M[i]) @ M[j]
        P = pts[j, k] @ T_ij[:3, :3].T + T_ij[:3, 3]
        Xi = pts[i, m]
        if K is None:
            dP = np.linalg.norm(P, axis=1)
            dX = np.linalg.norm(Xi, axis=1)
            out.append(np.concatenate([P / dP[:, None] - Xi / dX[:, None], (dP - dX)[:, None]], 1))
        else:
            uu = K.fx * P[:, 0] / P[:, 2] + K.cx - (m % K.width)
            vv = K.fy * P[:, 1] / P[:, 2] + K.cy - (m // K.width)
            out.append(np.stack([uu, vv, np.log(P[:, 2]) - np.log(Xi[:, 2])], 1))
    return np.concatenate(out)


@pytest.fixture(scope="module")
def rays():
    return ray_graph(n_keyframes=6, width=16, height=12, loop_every=3, seed=3)


@pytest.fixture(scope="module")
def rect():
    return rectified_graph(n_keyframes=5, width=32, height=30, seed=4)


def test_ray_residuals_match_independent_computation(rays):
    init = perturb(rays.poses_gt, generator=torch.Generator().manual_seed(0), rot=0.1, trans=0.1, log_scale=0.1)
    corr = rays.graph.correspondences()
    e, si = residuals(poses=init, points=rays.points, conf=rays.conf, corr=corr)
    ref = _independent_residuals(init, rays.points, corr)
    assert e.shape == (corr.k.numel(), 4)
    np.testing.assert_allclose(e.numpy(), ref, atol=1e-12)
    q = corr.q.double()
    np.testing.assert_allclose(si[:, 0].numpy(), (q.sqrt() / 0.003).numpy(), rtol=1e-6)
    np.testing.assert_allclose(si[:, 3].numpy(), (q.sqrt() / 10.0).numpy(), rtol=1e-6)
    # At the true poses every residual vanishes.
    e0, _ = residuals(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr)
    assert float(e0.abs().max()) < 1e-12


def test_calib_residuals_match_independent_computation(rect):
    cfg = SolverConfig(use_calib=True)
    init = perturb(rect.poses_gt, generator=torch.Generator().manual_seed(1), rot=0.01, trans=0.02,
                   log_scale=0.02)
    corr = rect.graph.correspondences()
    e, si = residuals(poses=init, points=rect.points, conf=rect.conf, corr=corr, config=cfg,
                      intrinsics=rect.intrinsics)
    ref = _independent_residuals(init, rect.points, corr, K=rect.intrinsics)
    assert e.shape == (corr.k.numel(), 3)
    ok = (si[:, 0] > 0).numpy()
    assert ok.mean() > 0.95
    np.testing.assert_allclose(e.numpy()[ok], ref[ok], atol=1e-9)
    e0, _ = residuals(poses=rect.poses_gt, points=rect.points, conf=rect.conf, corr=corr, config=cfg,
                      intrinsics=rect.intrinsics)
    assert float(e0.abs().max()) < 1e-9


def _huber_cost(e, si, k=1.345):
    x = (si * e).abs()
    return float(torch.where(x < k, 0.5 * x * x, k * x - 0.5 * k * k).sum())


@pytest.mark.parametrize("calib", [False, True])
def test_gradient_and_hessian_match_finite_differences(rays, rect, calib):
    sg = rect if calib else rays
    cfg = SolverConfig(use_calib=calib)
    K = sg.intrinsics if calib else None
    T = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(2), rot=0.01, trans=0.01, log_scale=0.01)
    corr = sg.graph.correspondences()
    lin = linearise(poses=T, points=sg.points, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    assert lin.free == sorted(set(corr.ii.tolist()))[1:]

    def res(P):
        e, si = residuals(poses=P, points=sg.points, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
        return e, si

    e0, si0 = res(T)
    w = (si0**2) * torch.where((si0 * e0).abs() < 1.345, 1.0, 1.345 / (si0 * e0).abs().clamp(min=1e-30))
    h = 1e-6
    g_num = torch.zeros_like(lin.g)
    J_num = torch.zeros(e0.numel(), lin.g.numel(), dtype=torch.float64)
    for b, kf in enumerate(lin.free):
        for c in range(7):
            xi = torch.zeros(7, dtype=torch.float64)
            xi[c] = h
            Tp, Tm = T.clone(), T.clone()
            Tp[kf] = sim3.retract(T[kf], xi)
            Tm[kf] = sim3.retract(T[kf], -xi)
            ep, sip = res(Tp)
            em, sim_ = res(Tm)
            g_num[7 * b + c] = (_huber_cost(ep, sip) - _huber_cost(em, sim_)) / (2 * h)
            J_num[:, 7 * b + c] = ((ep - em) / (2 * h)).reshape(-1)
    np.testing.assert_allclose(lin.g.numpy(), g_num.numpy(), rtol=1e-4, atol=1e-4 * float(g_num.abs().max()))
    H_num = J_num.T @ (w.reshape(-1, 1) * J_num)
    np.testing.assert_allclose(lin.H.numpy(), H_num.numpy(), rtol=1e-4, atol=1e-5 * float(H_num.abs().max()))


def test_ray_solver_converges_to_true_poses(rays):
    init = perturb(rays.poses_gt, generator=torch.Generator().manual_seed(5), rot=0.1, trans=0.1, log_scale=0.1)
    corr = rays.graph.correspondences()
    r = solve(poses=init, points=rays.points, conf=rays.conf, corr=corr, config=SolverConfig(max_iters=30))
    assert _pose_error(r.poses, rays.poses_gt) < 1e-6
    assert r.fixed == [0] and r.optimised == [1, 2, 3, 4, 5]
    assert torch.equal(r.poses[0], init[0])
    assert r.costs[-1] < 1e-6 * r.costs[0]
    assert r.n_iters < 30  # stopped on the step norm


def test_calib_solver_converges_to_true_poses(rect):
    init = perturb(rect.poses_gt, generator=torch.Generator().manual_seed(6), rot=0.03, trans=0.05,
                   log_scale=0.05)
    cfg = SolverConfig(use_calib=True, max_iters=30)
    r = solve(poses=init, points=rect.points, conf=rect.conf, corr=rect.graph.correspondences(), config=cfg,
              intrinsics=rect.intrinsics)
    assert _pose_error(r.poses, rect.poses_gt) < 1e-6


def test_float32_converges_and_keeps_dtype():
    sg = ray_graph(n_keyframes=8, width=24, height=16, loop_every=4, seed=8, dtype=torch.float32)
    init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(0), rot=0.05, trans=0.05, log_scale=0.05)
    r = solve(poses=init, points=sg.points, conf=sg.conf, corr=sg.graph.correspondences(),
              config=SolverConfig(max_iters=20, delta_norm=1e-6))
    assert r.poses.dtype == torch.float32
    assert _pose_error(r.poses.double(), sg.poses_gt.double()) < 1e-4


def test_sparse_and_dense_solves_agree(rays):
    init = perturb(rays.poses_gt, generator=torch.Generator().manual_seed(9), rot=0.1, trans=0.1, log_scale=0.1)
    corr = rays.graph.correspondences()
    a = solve(poses=init, points=rays.points, conf=rays.conf, corr=corr, config=SolverConfig(max_iters=3))
    b = solve(poses=init, points=rays.points, conf=rays.conf, corr=corr,
              config=SolverConfig(max_iters=3, dense_solve_max=0))
    assert _pose_error(a.poses, b.poses) < 1e-9


def test_chunking_does_not_change_the_result(rays):
    init = perturb(rays.poses_gt, generator=torch.Generator().manual_seed(10), rot=0.1, trans=0.1, log_scale=0.1)
    corr = rays.graph.correspondences()
    a = linearise(poses=init, points=rays.points, conf=rays.conf, corr=corr)
    b = linearise(poses=init, points=rays.points, conf=rays.conf, corr=corr, config=SolverConfig(chunk_pixels=50))
    torch.testing.assert_close(a.H, b.H, rtol=1e-10, atol=1e-6)
    torch.testing.assert_close(a.g, b.g, rtol=1e-10, atol=1e-6)


def test_subsampling_bounds_pixels_and_still_converges():
    sg = ray_graph(n_keyframes=6, width=32, height=24, loop_every=3, seed=11)
    init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(0), rot=0.05, trans=0.05, log_scale=0.05)
    r = solve(poses=init, points=sg.points, conf=sg.conf, corr=sg.graph.correspondences(),
              config=SolverConfig(max_iters=30, max_pixels_per_edge=64))
    assert _pose_error(r.poses, sg.poses_gt) < 1e-6
    from backend.solver import subsample

    s = subsample(sg.graph.correspondences(), max_per_edge=64)
    counts = s.offsets[1:] - s.offsets[:-1]
    assert int(counts.max()) <= 64 and int(counts.min()) > 0


def test_robust_to_gross_outliers():
    sg = ray_graph(n_keyframes=6, width=24, height=16, loop_every=3, seed=12)
    g = torch.Generator().manual_seed(1)
    pts = sg.points.clone()
    bad = torch.rand(pts.shape[:2], generator=g) < 0.05
    pts[bad] = pts[bad] * (1.5 + torch.rand(int(bad.sum()), 1, generator=g, dtype=torch.float64))
    init = perturb(sg.poses_gt, generator=g, rot=0.05, trans=0.05, log_scale=0.05)
    corr = sg.graph.correspondences()
    r = solve(poses=init, points=pts, conf=sg.conf, corr=corr, config=SolverConfig(max_iters=20))
    r_l2 = solve(poses=init, points=pts, conf=sg.conf, corr=corr, config=SolverConfig(max_iters=20, huber=1e9))
    assert _pose_error(r.poses, sg.poses_gt) < 0.3 * _pose_error(r_l2.poses, sg.poses_gt)
    assert _pose_error(r.poses, sg.poses_gt) < 2e-2


def test_unconstrained_keyframe_gives_zero_step_not_nan():
    sg = ray_graph(n_keyframes=3, width=8, height=6, extra_edges=0, seed=13)
    graph = KeyframeGraph()
    hw = 48
    z = torch.zeros(1, hw, dtype=torch.long)
    graph.add(ii=[0], jj=[1], matches=PairMatches(idx_i2j=z, valid_j=z.bool(), Q_j=z.float(), idx_j2i=z,
                                                  valid_i=z.bool(), Q_i=z.float()))
    init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(0), rot=0.05, trans=0.05, log_scale=0.05)
    r = solve(poses=init, points=sg.points, conf=sg.conf, corr=graph.correspondences())
    assert torch.isfinite(r.poses).all()
    torch.testing.assert_close(r.poses, init)
    assert r.step_norms == [0.0]


def test_keyframes_outside_the_graph_are_untouched(rays):
    n = rays.poses_gt.shape[0]
    poses = torch.cat([rays.poses_gt, sim3.identity(2, dtype=torch.float64)])
    points = torch.cat([rays.points, torch.ones(2, rays.points.shape[1], 3, dtype=torch.float64)])
    conf = torch.cat([rays.conf, torch.ones(2, rays.conf.shape[1], dtype=torch.float64)])
    init = perturb(poses, generator=torch.Generator().manual_seed(0), rot=0.05, trans=0.05, log_scale=0.05)
    r = solve(poses=init, points=points, conf=conf, corr=rays.graph.correspondences(),
              config=SolverConfig(max_iters=20))
    assert torch.equal(r.poses[n:], init[n:])
    assert _pose_error(r.poses[:n], rays.poses_gt) < 1e-6


def test_bad_inputs_raise_clear_errors(rays):
    corr = rays.graph.correspondences()
    with pytest.raises(BackendError, match="poses must be"):
        solve(poses=rays.poses_gt[:, :7], points=rays.points, conf=rays.conf, corr=corr)
    with pytest.raises(BackendError, match="outside"):
        solve(poses=rays.poses_gt[:3], points=rays.points[:3], conf=rays.conf[:3], corr=corr)
    with pytest.raises(BackendError, match="intrinsics"):
        solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr,
              config=SolverConfig(use_calib=True))
    with pytest.raises(BackendError, match="conf must be"):
        solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf[:, :5], corr=corr)
    with pytest.raises(BackendError, match="max_pixels_per_edge"):
        solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr,
              config=replace(SolverConfig(), max_pixels_per_edge=0))


@pytest.mark.parametrize("dense_max", [0, 10_000])
def test_part_of_the_graph_not_tied_to_the_fixed_keyframe_gives_zero_step(dense_max):
    """Edges (0, 1) and (2, 3) only: keyframes 2 and 3 keep a 7-DoF gauge freedom, so H is singular; both the
    sparse (pivot test) and the dense (Cholesky) path must refuse the step instead of moving the poses."""
    sg = ray_graph(n_keyframes=4, width=16, height=12, extra_edges=0, seed=3)
    graph = KeyframeGraph()
    for i, j in ((0, 1), (2, 3)):
        e = next(e for e in sg.graph._edges if (e.i, e.j) == (i, j))
        graph._edges.append(e)
    corr = graph.correspondences()
    init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(0), rot=0.05, trans=0.05, log_scale=0.05)
    r = solve(poses=init, points=sg.points, conf=sg.conf, corr=corr,
              config=SolverConfig(max_iters=2, dense_solve_max=dense_max))
    assert r.step_norms == [0.0]
    torch.testing.assert_close(r.poses, init)


def test_damped_system_scales_the_diagonal(rays):
    from backend.solver import _assemble, _edge_blocks, _setup

    T = perturb(rays.poses_gt, generator=torch.Generator().manual_seed(3), rot=0.02, trans=0.02, log_scale=0.02)
    cfg = SolverConfig()
    st = _setup(T, rays.points, rays.conf, rays.graph.correspondences(), cfg, None)
    H_loc, g_loc, _ = _edge_blocks(st, T.numpy(), T.dtype)
    system = _assemble(st, T.numpy(), H_loc, g_loc)
    H = system.dense()
    damped = system.damped(0.5)
    torch.testing.assert_close(damped.dense(), H + 0.5 * torch.diag(torch.diagonal(H)), rtol=1e-15, atol=0)
    assert torch.equal(damped.g, system.g)


def test_marquardt_takes_the_gauss_newton_steps_when_they_descend(rays, rect):
    for sg, K in ((rays, None), (rect, rect.intrinsics)):
        init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(4), rot=0.03, trans=0.03,
                       log_scale=0.03)
        corr = sg.graph.correspondences()
        out = {}
        for control in ("gauss-newton", "levenberg-marquardt"):
            cfg = SolverConfig(use_calib=K is not None, max_iters=6, step_control=control)
            out[control] = solve(poses=init, points=sg.points, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
        assert _pose_error(out["gauss-newton"].poses, out["levenberg-marquardt"].poses) < 1e-9


@pytest.mark.parametrize("calib", [False, True])
def test_huber_cost_equals_the_plain_residuals(rays, rect, calib):
    """``HuberCost`` (the safeguard's merit function, gathered once and padded per edge) against the Huber function
    applied to :func:`residuals` (the plain per-correspondence form), with outliers, projections leaving the image
    and a confidence gate."""
    from backend.solver import HuberCost

    sg = rect if calib else rays
    K = sg.intrinsics if calib else None
    g = torch.Generator().manual_seed(8)
    pts = sg.points.clone()
    bad = torch.rand(pts.shape[:2], generator=g) < 0.1
    pts[bad] = pts[bad] * 1.7
    cfg = SolverConfig(use_calib=calib, C_conf=1.2)
    corr = sg.graph.correspondences()
    cost = HuberCost(points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K, dtype=torch.float64,
                     device=torch.device("cpu"))
    for seed, size in ((0, 0.0), (1, 0.05), (2, 0.3)):
        T = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(seed), rot=size, trans=size,
                    log_scale=size) if size else sg.poses_gt
        e, si = residuals(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
        assert cost(T) == pytest.approx(_huber_cost(e, si), rel=1e-12)
        assert cost(T.numpy()) == cost(T)


def test_marquardt_refuses_steps_that_raise_the_cost():
    """A start far from the truth (2 rad) where plain Gauss-Newton ends at a higher Huber cost than it started
    (the failure that sent the demo network's keyframes 4e5 m away): the safeguarded solve never raises it."""
    from backend.solver import robust_cost

    sg = rectified_graph(n_keyframes=4, seed=5)
    K = sg.intrinsics
    init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(5), rot=2.0, trans=0.6, log_scale=0.6)
    corr = sg.graph.correspondences()
    cfg = SolverConfig(use_calib=True, max_iters=5)

    def cost(T):
        return robust_cost(poses=T, points=sg.points, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)

    gn = solve(poses=init, points=sg.points, conf=sg.conf, corr=corr, intrinsics=K,
               config=replace(cfg, step_control="gauss-newton"))
    lm = solve(poses=init, points=sg.points, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    assert cost(gn.poses) > 1.5 * cost(init)
    assert cost(lm.poses) <= cost(init)
    assert all(b <= a for a, b in zip(lm.costs, lm.costs[1:], strict=False))
    assert lm.costs[-1] == pytest.approx(cost(lm.poses))
    assert lm.n_iters == 5 and len(lm.step_norms) == 5


def test_marquardt_damps_a_refused_gauss_newton_step_and_then_descends():
    """A start (0.8 rad) where the undamped Gauss-Newton step overshoots: the safeguard refuses it, the damped retry
    is accepted, and the solve ends far below the start (a safeguard that refused without damping would retry the
    same step and stay at the start)."""
    from backend.solver import robust_cost

    sg = rectified_graph(n_keyframes=4, seed=5)
    K = sg.intrinsics
    init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(1), rot=0.8, trans=0.8 / 3,
                   log_scale=0.8 / 3)
    corr = sg.graph.correspondences()
    cfg = SolverConfig(use_calib=True, max_iters=8)

    def cost(T):
        return robust_cost(poses=T, points=sg.points, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)

    gn = solve(poses=init, points=sg.points, conf=sg.conf, corr=corr, intrinsics=K,
               config=replace(cfg, step_control="gauss-newton", max_iters=1))
    assert cost(gn.poses) > cost(init)  # the plain first step overshoots
    lm = solve(poses=init, points=sg.points, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    accepted = len(lm.costs) - 1
    assert lm.costs[0] == pytest.approx(cost(init))
    assert accepted >= 2  # the first try (the undamped step) was refused, so the first accepted one was damped
    assert lm.n_iters - accepted >= 2  # the first refusal and at least one more
    assert lm.costs[-1] < 0.1 * lm.costs[0]
    assert all(b < a for a, b in zip(lm.costs, lm.costs[1:], strict=False))
