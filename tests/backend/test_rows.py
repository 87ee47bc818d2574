"""backend.rows: row layout, gathered data and the bound row programs (through the solver's normal equations)."""

from __future__ import annotations

import pytest
import torch

from backend import rows, solver
from backend.config import SolverConfig
from tests.backend import reference_solver as ref
from tests.backend.synthetic import perturb, ray_graph, rectified_graph


@pytest.fixture(scope="module")
def rays():
    return ray_graph(n_keyframes=6, width=20, height=14, loop_every=3, seed=31)


@pytest.fixture(scope="module")
def rect():
    return rectified_graph(n_keyframes=5, width=32, height=30, seed=32)


@pytest.mark.parametrize("segment, expect", [(1024, 16), (10, 10), (5, 5)])
def test_row_length_is_a_multiple_of_16_within_the_segment(rays, segment, expect):
    corr = rays.graph.correspondences(max_per_edge=13)  # at most 13 per directed edge
    lay = rows.build_layout(corr, 280, segment=segment, chunk_pixels=64, dtype=torch.float64,
                            device=torch.device("cpu"))
    assert lay.segment == expect
    assert int((lay.q > 0).sum()) == corr.k.numel()
    assert lay.rows_per_chunk == max(1, 64 // expect)


def _compare(sg, pts, cfg, K=None):
    T = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(3), rot=0.03, trans=0.03, log_scale=0.03)
    corr = sg.graph.correspondences()
    a = solver.linearise(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    b = ref.linearise(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    torch.testing.assert_close(a.H, b.H, rtol=1e-10, atol=1e-12 * float(b.H.abs().max()))
    torch.testing.assert_close(a.g, b.g, rtol=1e-10, atol=1e-12 * float(b.g.abs().max()))
    assert a.cost == pytest.approx(b.cost, rel=1e-10)
    assert torch.isfinite(a.H).all()


@pytest.mark.parametrize("cache_bytes", [1 << 30, 0])
def test_zero_measured_points_get_no_weight_like_the_reference(rays, cache_bytes):
    pts = rays.points.clone()
    pts[1, :40] = 0.0  # measured points of norm 0: their correspondences must drop out, without NaN
    _compare(rays, pts, SolverConfig(segment_pixels=48, chunk_pixels=100, cache_bytes=cache_bytes))


@pytest.mark.parametrize("cache_bytes", [1 << 30, 0])
def test_points_behind_the_camera_get_no_weight_like_the_reference(rect, cache_bytes):
    pts = rect.points.clone()
    pts[2, 100:160, 2] = -1.0  # measured depth <= 0
    pts[3, 10:30, 2] = 1e-9
    _compare(rect, pts, SolverConfig(use_calib=True, segment_pixels=32, chunk_pixels=70, cache_bytes=cache_bytes),
             rect.intrinsics)


def test_cached_and_regathered_programs_give_the_same_grams(rays):
    cfg = SolverConfig(segment_pixels=32, chunk_pixels=96)
    corr = rays.graph.correspondences()
    st = solver._setup(rays.poses_gt, rays.points, rays.conf, corr, cfg, None)
    p = st.prob
    regather = rows.RowProgram(p.layout, p.mode, cfg, None, dtype=p.points.dtype, device=p.points.device,
                               cache=False)
    regather.load(p, cfg)
    M = torch.eye(4, dtype=torch.float64).expand(corr.n_edges, 4, 4).clone()
    M[:, :3, 3] = 0.1
    a7, a5 = (x.clone() for x in st.program.run(M))
    b7, b5 = regather.run(M)
    assert torch.equal(a7, b7) and torch.equal(a5, b5)


def test_program_is_reused_and_restores_dropped_slots(rays):
    """The bound program is cached with the layout; a solve that drops slots (zero-norm points) must not leave
    them dropped for the next solve on valid maps."""
    cfg = SolverConfig(segment_pixels=48, chunk_pixels=100)
    corr = rays.graph.correspondences()
    T = perturb(rays.poses_gt, generator=torch.Generator().manual_seed(4), rot=0.03, trans=0.03, log_scale=0.03)
    first = solver.linearise(poses=T, points=rays.points, conf=rays.conf, corr=corr, config=cfg)
    (prog,) = [v for k, v in corr.cache.items() if k[0] == "program"]
    bad = rays.points.clone()
    bad[2, :50] = 0.0
    dropped = solver.linearise(poses=T, points=bad, conf=rays.conf, corr=corr, config=cfg)
    again = solver.linearise(poses=T, points=rays.points, conf=rays.conf, corr=corr, config=cfg)
    (prog2,) = [v for k, v in corr.cache.items() if k[0] == "program"]
    assert prog2 is prog
    assert not torch.allclose(dropped.H, first.H)
    assert torch.equal(again.H, first.H) and torch.equal(again.g, first.g)
    ref_dropped = ref.linearise(poses=T, points=bad, conf=rays.conf, corr=corr, config=cfg)
    torch.testing.assert_close(dropped.H, ref_dropped.H, rtol=1e-10, atol=1e-12 * float(ref_dropped.H.abs().max()))


def test_weight_constants_follow_the_sigmas(rays):
    cfg = SolverConfig()
    corr = rays.graph.correspondences()
    st = solver._setup(rays.poses_gt, rays.points, rays.conf, corr, cfg, None)
    lay = st.prob.layout
    c1, ks = rows.weight_constants(lay.q, st.prob.mode, cfg.huber)
    s = torch.sqrt(lay.q)[:, None] / torch.tensor([cfg.sigma_ray] * 3 + [cfg.sigma_dist], dtype=lay.q.dtype)[:, None]
    used = lay.q > 0
    torch.testing.assert_close(c1, torch.sqrt(cfg.huber * s))
    torch.testing.assert_close(ks.transpose(1, 2)[used], (cfg.huber / s).transpose(1, 2)[used])
    assert bool(torch.isinf(ks.transpose(1, 2)[~used]).all())
    assert bool((c1.transpose(1, 2)[~used] == 0).all())


def test_a_reused_program_follows_the_confidence_gate_of_each_solve(rays):
    corr = rays.graph.correspondences()
    for c_conf in (0.0, 2.5, 0.0):
        cfg = SolverConfig(C_conf=c_conf, segment_pixels=48, chunk_pixels=100)
        a = solver.linearise(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr, config=cfg)
        b = ref.linearise(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr, config=cfg)
        torch.testing.assert_close(a.H, b.H, rtol=1e-10, atol=1e-12 * float(b.H.abs().max()))
