"""The windowed backend solve and the loop pass (backend/window.py, backend/pose_graph.py, Backend.optimise).

The backend runs here on synthetic ray graphs (tests/backend/synthetic.py) through a store of plain arrays, so a
test builds no keyframe and runs no network: the graph is handed to the backend, the poses start drifted, and the
solves run as they do after a keyframe or a loop closure.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from backend.backend import Backend, _MapCache
from backend.config import BackendConfig, SolverConfig
from backend.errors import BackendError
from backend.pose_graph import edge_residuals, solve_pose_graph
from backend.solver import solve
from backend.window import plan_window, select_edges
from geometry import sim3
from tests.backend.synthetic import ray_graph


class ArrayStore:
    """The part of a keyframe store the solve reads: poses and zero-copy maps."""

    def __init__(self, poses: torch.Tensor, points: torch.Tensor, conf: torch.Tensor) -> None:
        self.T = poses.to(torch.float64).clone()
        self.points, self.conf = points.float(), conf.float()
        self.writes: list[list[int]] = []

    def __len__(self) -> int:
        return int(self.T.shape[0])

    def poses(self) -> torch.Tensor:
        return self.T.clone()

    def set_poses(self, indices, T_WC) -> None:  # noqa: ANN001
        self.writes.append([int(i) for i in indices])
        self.T[torch.as_tensor(list(indices), dtype=torch.long)] = T_WC.to(torch.float64)

    def maps(self, n: int):  # noqa: ANN201
        return self.points[:n], self.conf[:n]


def drifted(poses_gt: torch.Tensor, *, rate: float = 0.01) -> torch.Tensor:
    """Tracking-like drift: keyframe ``k`` off by ``Exp(k·rate·xi)`` (rotation, translation and scale grow along the
    chain; keyframe 0 exact)."""
    n = poses_gt.shape[0]
    xi = torch.tensor([1.0, -0.5, 0.3, 0.2, 0.3, -0.2, 0.5], dtype=torch.float64) * rate
    return sim3.compose(sim3.exp(torch.arange(n, dtype=torch.float64)[:, None] * xi), poses_gt.double())


def pose_error(T: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """``[N]`` camera-centre distance to the truth (keyframe 0 is exact in both: no alignment needed)."""
    return (T[:, :3] - gt[:, :3].double()).norm(dim=1)


def backend_on(sg, poses: torch.Tensor, **solver) -> tuple[Backend, ArrayStore]:  # noqa: ANN001
    store = ArrayStore(poses, sg.points, sg.conf)
    cfg = BackendConfig(solver=replace(SolverConfig(), **solver))
    be = Backend(predictor=None, keyframes=store, tokens=object(), config=cfg)  # type: ignore[arg-type]
    be.graph = sg.graph
    return be, store


N = 40


@pytest.fixture(scope="module")
def loop_graph():
    """A 40-keyframe chain (edges to the two previous keyframes) whose last keyframe closes the loop onto
    keyframe 0."""
    return ray_graph(n_keyframes=N, width=16, height=12, overlap=0.7, extra_edges=1, extra_pairs=((0, N - 1),),
                     invalid_frac=0.1, seed=3)


def test_plan_takes_the_recent_keyframes_their_outside_neighbours_fixed(loop_graph):
    corr = loop_graph.graph.correspondences()
    assert plan_window(corr=corr, window=None, new_edges=[]) is None
    assert plan_window(corr=corr, window=N, new_edges=[]) is None  # the whole graph fits: today's full solve
    plan = plan_window(corr=corr, window=8, new_edges=[(N - 2, N - 1)])
    assert plan is not None and plan.loop_edges == []
    # the loop edge (0, 39) is old here: 0 enters fixed, as 30 and 31 (edges to 32 and 33)
    assert plan.free == list(range(N - 8, N)) and plan.fixed == [0, N - 10, N - 9]
    for e in plan.edges.tolist():
        assert int(corr.ii[e]) in plan.free or int(corr.jj[e]) in plan.free
    new = plan_window(corr=corr, window=8, new_edges=[(0, N - 1), (5, N - 1)])
    assert new is not None and new.loop_edges == [(0, N - 1), (5, N - 1)]
    assert 5 in new.free and 0 in new.fixed  # a loop keyframe moves, the gauge never does
    assert {3, 4, 6, 7} <= set(new.fixed)  # 5's neighbours hold it


def test_sub_problem_equals_the_full_solve_when_it_covers_the_graph():
    """select_edges with every edge and ``fixed=`` the gauge reproduce the full solve (renumbered ids included)."""
    sg = ray_graph(n_keyframes=12, width=16, height=12, extra_pairs=((0, 11),), seed=1)
    corr = sg.graph.correspondences()
    init = drifted(sg.poses_gt, rate=0.02).float()
    full = solve(poses=init, points=sg.points.float(), conf=sg.conf.float(), corr=corr)
    # the same keyframes at other positions: a store where they are ids 3, 5, 6, ... (gaps, unused ids)
    ids = [3 + k + k // 4 for k in range(12)]
    big = 3 + 11 + 11 // 4 + 1
    mapping = torch.tensor(ids)
    spread = type(corr)(ii=mapping[corr.ii], jj=mapping[corr.jj], offsets=corr.offsets, k=corr.k, m=corr.m,
                        q=corr.q)
    P = torch.zeros(big, sg.points.shape[1], 3)
    C = torch.ones(big, sg.points.shape[1])
    P[mapping], C[mapping] = sg.points.float(), sg.conf.float()
    T = sim3.identity(big)
    T[mapping] = init
    sub = select_edges(spread, torch.arange(spread.n_edges), ids=ids)
    assert torch.equal(sub.ii, corr.ii) and torch.equal(sub.k, corr.k)
    part = solve(poses=T[mapping], points=P[mapping], conf=C[mapping], corr=sub, fixed=[0])
    assert part.optimised == full.optimised
    assert torch.allclose(part.poses.double(), full.poses.double(), atol=1e-5)
    with pytest.raises(BackendError, match="gauge"):
        solve(poses=T[mapping], points=P[mapping], conf=C[mapping], corr=sub, fixed=[99])
    # the backend: a window of at least the graph's keyframes is today's full solve, pose for pose
    got = {}
    for window in (None, 12, 50):
        be, store = backend_on(sg, init, window=window)
        be._new_edges = [(10, 11), (0, 11)]
        be.optimise()
        got[window] = store.T
        assert be.window_report()["windowed_solves"] == 0 and be.window_report()["loop_passes"] == 0
    assert torch.equal(got[None], got[12]) and torch.equal(got[None], got[50])
    assert torch.allclose(got[None], full.poses.double(), atol=1e-5)


def test_window_solve_moves_only_the_window_and_its_size_is_bounded():
    """Rows per solve do not grow with the map: the same window on a 30- and a 60-keyframe chain solves the same
    number of correspondences and keyframes; without a window they double."""
    sizes = {}
    for n in (30, 60):
        sg = ray_graph(n_keyframes=n, width=16, height=12, extra_edges=1, seed=0)
        init = drifted(sg.poses_gt, rate=0.01)
        be, store = backend_on(sg, init, window=6)
        be._new_edges = [(n - 2, n - 1), (n - 3, n - 1)]
        res = be.optimise()
        assert res is not None and sorted(res.optimised) == list(range(n - 6, n))
        moved = torch.ne(store.T, init).any(dim=1)
        assert torch.equal(torch.nonzero(moved).reshape(-1), torch.arange(n - 6, n))  # all else untouched
        assert store.writes == [list(range(n - 6, n))]
        sizes[n] = (be._solved_corr.n_edges, int(be._solved_corr.k.numel()), len(res.fixed) + len(res.optimised))
        full = sg.graph.correspondences()
        sizes[n] += (full.n_edges,)
    assert sizes[30][0] == sizes[60][0] and sizes[30][2] == sizes[60][2]  # directed edges, keyframes
    assert abs(sizes[30][1] - sizes[60][1]) < 0.05 * sizes[30][1] and sizes[60][1] <= sizes[60][0] * 16 * 12
    assert sizes[60][3] > 1.9 * sizes[30][3]
    assert be.window_report()["windowed_solves"] == 1 and be.window_report()["max_keyframes_in_solve"] == 8


def test_loop_pass_corrects_keyframes_far_outside_the_window(loop_graph):
    """A drifted chain closes a loop onto keyframe 0: with the loop pass the keyframes far from the window (ids
    5-30, window 6) come back towards the truth; without it they stay exactly where they were."""
    sg = loop_graph
    init = drifted(sg.poses_gt, rate=0.01)
    err0 = pose_error(init, sg.poses_gt)
    far = torch.arange(5, 31)
    out = {}
    for loop_pass in (True, False):
        be, store = backend_on(sg, init, window=6, loop_pass=loop_pass)
        be._new_edges = [(N - 3, N - 1), (N - 2, N - 1), (0, N - 1)]
        be.optimise()
        out[loop_pass] = (pose_error(store.T, sg.poses_gt), be.window_report(), store.T.clone())
    err_on, rep_on, _ = out[True]
    err_off, rep_off, T_off = out[False]
    assert rep_on["loop_passes"] == 1 and rep_off["loop_passes"] == 0 and rep_on["loop_ms_max"] > 0
    assert torch.equal(T_off[far], init[far])  # no pass: nothing outside the window moved
    assert float(err_on[far].mean()) < 0.25 * float(err0[far].mean())
    assert float(err_on[N - 6:].max()) < 0.25 * float(err0[N - 6:].max())  # and the window lies on the loop
    assert float(err_off[far].mean()) == pytest.approx(float(err0[far].mean()))


def test_pose_graph_spreads_a_loop_error_along_a_ring():
    """Odometry with a constant bias around a ring plus one exact loop edge: the pose graph closes the loop (the
    last pose's error drops tenfold, the largest error by 40 %: a bias shared by every edge cannot be told apart
    from the path), the cost never increases, the fixed pose stays."""
    g = torch.Generator().manual_seed(0)
    n = 30
    step = torch.tensor([0.2, 0.0, 0.0, 0.0, 0.0, 2 * torch.pi / n, 0.0], dtype=torch.float64)
    gt = [sim3.identity(dtype=torch.float64)]
    for _ in range(n - 1):
        gt.append(sim3.compose(gt[-1], sim3.exp(step + 0.01 * torch.randn(7, generator=g, dtype=torch.float64))))
    gt = torch.stack(gt)
    ii = torch.cat([torch.arange(n - 1), torch.tensor([0])])
    jj = torch.cat([torch.arange(1, n), torch.tensor([n - 1])])
    Z = sim3.relative(gt[ii], gt[jj])
    bias = sim3.exp(torch.tensor([0.01, 0.005, 0.0, 0.002, 0.0, 0.004, 0.003], dtype=torch.float64))
    Z[: n - 1] = sim3.compose(Z[: n - 1], bias.expand(n - 1, 8))  # odometry biased, the loop edge exact
    start = [gt[0]]
    for k in range(n - 1):
        start.append(sim3.compose(start[-1], Z[k]))
    start = torch.stack(start)
    assert float(edge_residuals(start, ii, jj, Z)[: n - 1].abs().max()) < 1e-9  # start = dead reckoning
    r = solve_pose_graph(poses=start, ii=ii, jj=jj, measurements=Z, fixed=[0])
    e0, e1 = pose_error(start, gt), pose_error(r.poses, gt)
    assert torch.equal(r.poses[0], start[0])
    assert all(b <= a for a, b in zip(r.costs, r.costs[1:], strict=False)) and r.costs[-1] < 0.05 * r.costs[0]
    assert float(e1[1:].max()) < 0.6 * float(e0[1:].max()) and float(e1[-1]) < 0.1 * float(e0[-1])


def test_pose_graph_jacobian_matches_finite_differences():
    """The residual Jacobian the pose graph assembles (J_j = Jr^-1(r)·Adj(T_j^-1), J_i = -J_j) against central
    differences of the residual under left perturbations of each pose."""
    g = torch.Generator().manual_seed(2)
    T = sim3.exp(0.5 * torch.randn(2, 7, generator=g, dtype=torch.float64))
    Z = sim3.compose(sim3.relative(T[:1], T[1:]), sim3.exp(0.2 * torch.randn(1, 7, generator=g,
                                                                            dtype=torch.float64)))
    ii, jj = torch.tensor([0]), torch.tensor([1])
    r = edge_residuals(T, ii, jj, Z)[0]
    J_j = sim3.right_jacobian_inv(r) @ sim3.adjoint(sim3.inverse(T[1]))
    eps = 1e-6
    for node, J in ((1, J_j), (0, -J_j)):
        num = torch.zeros(7, 7, dtype=torch.float64)
        for k in range(7):
            d = torch.zeros(7, dtype=torch.float64)
            d[k] = eps
            Tp, Tm = T.clone(), T.clone()
            Tp[node], Tm[node] = sim3.retract(T[node], d), sim3.retract(T[node], -d)
            num[:, k] = (edge_residuals(Tp, ii, jj, Z)[0] - edge_residuals(Tm, ii, jj, Z)[0]) / (2 * eps)
        assert torch.allclose(num, J, atol=1e-6), (node, (num - J).abs().max())


class ChunkedStore(ArrayStore):
    """A store whose maps span buffer chunks (no zero-copy view of them all: ``maps`` gives None), read keyframe by
    keyframe with a write counter, as ``SharedKeyframeStore`` past its first chunk."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.read: list[int] = []

    def maps(self, n: int):  # noqa: ANN201, ARG002
        return None

    def map_version(self, i: int) -> int:  # noqa: ARG002
        return 0

    def map_arrays(self, i: int):  # noqa: ANN201
        self.read.append(i)
        return self.points[i].reshape(-1, 3), self.conf[i].reshape(-1)


def test_window_solve_copies_only_the_window_maps_when_the_store_has_no_view_of_them_all():
    """Past one buffer chunk the backend copies maps: a windowed solve copies only its keyframes' maps and keeps at
    most about twice that many, solve after solve, and solves exactly as with the zero-copy view."""
    n, w = 40, 6
    sg = ray_graph(n_keyframes=n, width=16, height=12, extra_edges=1, seed=0)
    init = drifted(sg.poses_gt, rate=0.01)
    ref, ref_store = backend_on(sg, init, window=w)
    ref._new_edges = [(n - 2, n - 1)]
    ref.optimise()
    store = ChunkedStore(init, sg.points, sg.conf)
    be = Backend(predictor=None, keyframes=store, tokens=object(),  # type: ignore[arg-type]
                 config=BackendConfig(solver=replace(SolverConfig(), window=w)))
    be.graph = sg.graph
    be._new_edges = [(n - 2, n - 1)]
    res = be.optimise()
    torch.testing.assert_close(store.T, ref_store.T)
    in_solve = len(res.fixed) + len(res.optimised)
    assert sorted(set(store.read)) == sorted(res.fixed + res.optimised)  # the window's maps, nothing else
    assert be._maps.points is None  # the whole-map cache was never filled
    for _ in range(3):  # unchanged maps are not copied again
        be._new_edges = [(n - 2, n - 1)]
        be.optimise()
    assert be._window_maps.n_copied == in_solve
    assert be._window_maps.points.shape[0] <= 2 * in_solve


def test_window_map_cache_reuses_the_slots_of_keyframes_no_longer_asked_for():
    sg = ray_graph(n_keyframes=30, width=8, height=6, seed=1)
    store = ChunkedStore(sg.poses_gt, sg.points, sg.conf)
    cache = _MapCache()
    for start in range(0, 24, 2):  # a window of 6 sliding along the chain
        ids = list(range(start, start + 6))
        pts, conf = cache.gather(store, ids, device=torch.device("cpu"), dtype=torch.float32)
        torch.testing.assert_close(pts, sg.points[ids].reshape(6, -1, 3).float())
        torch.testing.assert_close(conf, sg.conf[ids].reshape(6, -1).float())
    assert cache.points.shape[0] <= 12 and len(cache.slot_of) <= 12
    assert cache.n_copied == 6 + 11 * 2  # each keyframe's map once
