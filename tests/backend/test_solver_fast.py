"""The batched solver against the first implementation (kept as ``tests/backend/reference_solver.py``)."""

from __future__ import annotations

import gc
import weakref
from dataclasses import replace

import pytest
import torch

from backend import solver
from backend.config import SolverConfig
from backend.rows import RowProgram
from geometry import sim3
from tests.backend import reference_solver as ref
from tests.backend.synthetic import perturb, ray_graph, rectified_graph


@pytest.fixture(scope="module")
def rays():
    return ray_graph(n_keyframes=7, width=20, height=14, loop_every=3, seed=21)


@pytest.fixture(scope="module")
def rect():
    return rectified_graph(n_keyframes=5, width=32, height=30, seed=22)


def _noisy(points: torch.Tensor, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return points * (1.0 + 0.02 * torch.randn(points.shape[:2], generator=g, dtype=points.dtype))[..., None]


# Layouts that cut edges into several rows, put several rows into a chunk, and leave a short last chunk.
LAYOUTS = [dict(), dict(segment_pixels=37, chunk_pixels=100), dict(segment_pixels=1, chunk_pixels=1),
           dict(segment_pixels=64, chunk_pixels=10_000, cache_bytes=0)]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("calib", [False, True])
def test_normal_equations_equal_the_reference(rays, rect, calib, layout):
    sg = rect if calib else rays
    K = sg.intrinsics if calib else None
    cfg = replace(SolverConfig(use_calib=calib), **layout)
    T = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(3), rot=0.03, trans=0.03, log_scale=0.03)
    pts = _noisy(sg.points, 4)
    corr = sg.graph.correspondences()
    a = solver.linearise(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    b = ref.linearise(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    assert a.free == b.free
    scale = float(b.H.abs().max())
    torch.testing.assert_close(a.H, b.H, rtol=1e-10, atol=1e-12 * scale)
    torch.testing.assert_close(a.g, b.g, rtol=1e-10, atol=1e-12 * float(b.g.abs().max()))
    assert a.cost == pytest.approx(b.cost, rel=1e-10)


def test_huber_outliers_and_confidence_gate_equal_the_reference(rays):
    """Gross outliers (robust weights below 1 on many rows) and a confidence threshold that drops pixels."""
    g = torch.Generator().manual_seed(5)
    pts = rays.points.clone()
    bad = torch.rand(pts.shape[:2], generator=g) < 0.1
    pts[bad] = pts[bad] * 1.7
    cfg = SolverConfig(C_conf=2.5, segment_pixels=50, chunk_pixels=120)
    corr = rays.graph.correspondences()
    a = solver.linearise(poses=rays.poses_gt, points=pts, conf=rays.conf, corr=corr, config=cfg)
    b = ref.linearise(poses=rays.poses_gt, points=pts, conf=rays.conf, corr=corr, config=cfg)
    torch.testing.assert_close(a.H, b.H, rtol=1e-10, atol=1e-12 * float(b.H.abs().max()))
    torch.testing.assert_close(a.g, b.g, rtol=1e-10, atol=1e-12 * float(b.g.abs().max()))


@pytest.mark.parametrize("calib", [False, True])
def test_solve_equals_the_reference(rays, rect, calib):
    sg = rect if calib else rays
    K = sg.intrinsics if calib else None
    cfg = SolverConfig(use_calib=calib, max_iters=5, delta_norm=0.0, segment_pixels=40, chunk_pixels=90,
                       step_control="gauss-newton")  # the reference takes every step
    T = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(6), rot=0.03, trans=0.03, log_scale=0.03)
    pts = _noisy(sg.points, 7)
    corr = sg.graph.correspondences()
    a = solver.solve(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    b = ref.solve(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg, intrinsics=K)
    assert a.n_iters == b.n_iters == 5
    assert float(sim3.log(sim3.relative(a.poses, b.poses)).abs().max()) < 1e-10
    assert a.costs == pytest.approx(b.costs, rel=1e-9)


def test_float32_solve_close_to_the_float64_reference():
    sg = ray_graph(n_keyframes=10, width=24, height=16, loop_every=4, seed=23, dtype=torch.float32)
    T = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(0), rot=0.03, trans=0.03, log_scale=0.03)
    pts = _noisy(sg.points, 8)
    corr = sg.graph.correspondences()
    cfg = SolverConfig(max_iters=10, delta_norm=0.0)
    a = solver.solve(poses=T, points=pts, conf=sg.conf, corr=corr, config=cfg)
    b = ref.solve(poses=T.double(), points=pts.double(), conf=sg.conf.double(), corr=corr, config=cfg)
    assert a.poses.dtype == torch.float32
    assert float(sim3.log(sim3.relative(a.poses.double(), b.poses)).abs().max()) < 1e-4


@pytest.mark.parametrize("cap", [1, 7, 64, 10_000])
def test_subsample_equals_the_reference(rays, cap):
    corr = rays.graph.correspondences()
    a = solver.subsample(corr, max_per_edge=cap)
    b = ref.subsample(corr, max_per_edge=cap)
    for f in ("ii", "jj", "offsets", "k", "m", "q"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f


def test_layout_is_built_once_per_correspondence_set(rays):
    corr = rays.graph.correspondences()
    cfg = SolverConfig(max_iters=1)
    solver.solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr, config=cfg)
    (lay,) = [v for k, v in corr.cache.items() if k[0] == "layout"]
    solver.solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr, config=cfg)
    assert [v for k, v in corr.cache.items() if k[0] == "layout"] == [lay]
    assert rays.graph.correspondences() is corr  # the graph hands out the same object until it changes
    # Every correspondence appears exactly once in the padded rows, in order.
    n = corr.k.numel()
    assert int((lay.q > 0).sum()) == n
    assert torch.equal(lay.flat_j[lay.q > 0] % rays.points.shape[1], corr.k.long())


def test_bad_layout_settings_raise(rays):
    corr = rays.graph.correspondences()
    with pytest.raises(solver.BackendError, match="segment_pixels"):
        solver.solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr,
                     config=SolverConfig(segment_pixels=0))


@pytest.mark.parametrize("cache_bytes", [1 << 30, 0], ids=["cached-data", "refilled-per-chunk"])
def test_a_dropped_correspondence_set_frees_its_solver_state_without_the_cycle_collector(rays, cache_bytes):
    """The layout, the bound program and its buffers must not form a reference cycle: the backend replaces its
    correspondences after every new edge, and cyclic garbage is collected only now and then (a 1500-frame run's
    backend held up to 700 MiB of dead solver buffers before this held)."""
    corr = rays.graph.correspondences()
    cfg = SolverConfig(max_iters=1, chunk_pixels=64, cache_bytes=cache_bytes)
    solver.solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr, config=cfg)
    (lay,) = [v for k, v in corr.cache.items() if k[0] == "layout"]
    progs = [v for v in [*corr.cache.values(), *lay.derived.values()] if isinstance(v, RowProgram)]
    assert len(progs) == 1 and progs[0].cache is bool(cache_bytes)
    held = [weakref.ref(progs[0]), weakref.ref(lay)]
    del progs, lay
    gc.disable()
    try:
        corr.cache.clear()
        assert [r() for r in held] == [None, None]
    finally:
        gc.enable()


def test_the_cached_program_keeps_no_solve_maps_after_a_solve(rays):
    """Between solves the cached program holds its rows but not the last solve's pointmaps (in calibrated mode a
    constrained copy of every map, which would otherwise grow the backend by a pointmap per keyframe)."""
    corr = rays.graph.correspondences()
    solver.solve(poses=rays.poses_gt, points=rays.points, conf=rays.conf, corr=corr, config=SolverConfig(max_iters=2))
    (prog,) = [v for k, v in corr.cache.items() if k[0] == "program"]
    assert prog.prob is None
    with pytest.raises(ValueError, match="load"):
        prog.run(torch.eye(4, dtype=rays.points.dtype).expand(corr.n_edges * 2, 4, 4))
