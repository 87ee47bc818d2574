"""The backend component end to end: frontend tracker + oracle predictor + backend on synthetic sequences."""

from __future__ import annotations

import pytest
import torch

from backend.backend import Backend, PredictionTokens
from backend.config import BackendConfig, RetrievalConfig
from backend.errors import BackendError
from frontend.fusion import init_map
from frontend.keyframes import KeyframeStore
from frontend.predictor import OracleConfig, OraclePredictor
from frontend.synthetic import default_intrinsics
from frontend.tracker import Tracker
from geometry.align import alignment_residuals, umeyama
from tests.backend.scenario import OracleTokens, ate, circle_poses, make_frames, run


def _tracked(n_frames: int = 20):
    frames = make_frames(circle_poses(48, turns=0.8))[:n_frames]
    K = default_intrinsics(48, 36)
    pred = OraclePredictor(K, config=OracleConfig(depth_noise=0.01))
    store = KeyframeStore()
    tr = Tracker(pred, keyframes=store, intrinsics=K)
    kfs = []
    for f in frames:
        r = tr.step(f)
        if r.new_keyframe:
            kfs.append(r.kf_index)
    return frames, pred, store, K, kfs


def test_edges_consecutive_always_and_unrelated_rejected():
    frames, pred, store, K, kfs = _tracked()
    assert len(kfs) >= 3
    be = Backend(predictor=pred, keyframes=store, tokens=OracleTokens(K),
                 config=BackendConfig(retrieval=RetrievalConfig(min_score=-1.0)))
    reports = [be.add_keyframe(k) for k in kfs]
    assert reports[0].added == [] and reports[0].candidates == []
    for k, rep in zip(kfs[1:], reports[1:], strict=True):
        assert k - 1 in rep.added  # the sequential edge is always kept
        for c, (fa, fb) in rep.match_fractions.items():
            if c != k - 1:  # retrieved candidates pass only with enough matches both ways
                assert (c in rep.added) == (min(fa, fb) >= 0.1)
    assert len(be.graph) >= len(kfs) - 1
    with pytest.raises(BackendError, match="already"):
        be.add_keyframe(kfs[0])
    with pytest.raises(BackendError, match="not in the store"):
        be.add_keyframe(len(store))
    before = store.poses().clone()
    res = be.optimise()
    assert res is not None and res.fixed == [0] and torch.equal(store.poses()[0], before[0])
    assert res.costs[-1] <= res.costs[0]
    rep = be.memory_report()
    assert rep["bytes_per_keyframe"] > 0 and rep["edges"] == len(be.graph)
    n_corr = be.graph.correspondences().k.numel()  # both directions of every edge
    assert 60 * n_corr <= rep["solver_cache_bytes"] <= 400 * n_corr


def test_relocalisation_failure_changes_nothing():
    frames, pred, store, K, kfs = _tracked()
    be = Backend(predictor=pred, keyframes=store, tokens=OracleTokens(K))
    for k in kfs:
        be.step_keyframe(k)
    n, edges, poses = len(store), len(be.graph), store.poses().clone()
    black = make_frames(circle_poses(48, turns=0.8), cut=range(0, 48))[5]
    p = pred.mono(black)
    out = be.relocalise(black, init_map(p.X, p.C))
    assert not out.success and out.reason
    assert len(store) == n and len(be.graph) == edges and torch.equal(store.poses(), poses)
    assert be.n_reloc_failures == 1


def test_prediction_tokens_pool_descriptors():
    frames, pred, store, K, kfs = _tracked(3)
    t = PredictionTokens(pred).tokens(store[0])
    assert t.shape == (6, 24) and torch.isfinite(t).all()


@pytest.mark.slow
def test_loop_closure_with_scale_drift_halves_ate():
    """Oracle with injected scale drift (1 %/frame) and 1 degree pair-pose noise around a closed circle."""
    frames = make_frames(circle_poses(60, turns=1.15))
    oracle = OracleConfig(depth_noise=0.01, rot_noise_deg=1.0, seed=0)
    off = run(frames, backend_on=False, oracle=oracle, drift=0.01)
    on = run(frames, backend_on=True, oracle=oracle, drift=0.01)
    print(f"ATE backend off {off.ate:.4f} m, on {on.ate:.4f} m; loop edges {on.backend.loop_edges}")
    assert on.backend.loop_edges, "no loop edge was found"
    assert any(j - i > 5 for i, j in on.backend.loop_edges)  # a real loop, not a neighbour
    assert on.ate <= 0.5 * off.ate
    assert on.n_lost == 0 and len(on.frame_ids) == len(frames)


@pytest.mark.slow
def test_cut_recovers_by_relocalisation_consistently():
    """Frames 20-23 are black (no depth): tracking is lost, relocalisation fails on them, then succeeds."""
    cut = range(20, 24)
    frames = make_frames(circle_poses(48, turns=0.8), cut=cut, width=64, height=48)
    r = run(frames, backend_on=True, oracle=OracleConfig(depth_noise=0.01, seed=0))
    be = r.backend
    assert be.n_relocs == 1 and be.n_reloc_failures == len(cut)
    ids = r.frame_ids
    assert max(ids) == len(frames) - 1  # tracking continued to the end
    assert not set(cut) & set(ids)
    gt = torch.stack([frames[i].T_WC_gt for i in ids])
    pre = [k for k, i in enumerate(ids) if i < cut.start]
    post = [k for k, i in enumerate(ids) if i >= cut.stop]
    # Align on the frames before the cut only, then measure the frames after it in that same frame.
    R, t, s = umeyama(r.poses[pre, :3], gt[pre, :3])
    err_post = float(alignment_residuals(r.poses[post, :3], gt[post, :3], R, t, s).pow(2).mean().sqrt())
    print(f"ATE all {r.ate:.4f} m, after the cut (aligned on before) {err_post:.4f} m")
    assert r.ate < 0.05
    assert err_post < 0.08
    assert ate(r.poses[post], gt[post]) < 0.05


def test_encoder_tokens_with_the_real_network_class():
    import model
    from backend.backend import EncoderTokens
    from frontend.keyframes import Frame

    torch.manual_seed(0)
    net = model.MASt3R(model.get_preset("test-small")).eval()
    rgb = (torch.rand(32, 48, 3) * 255).to(torch.uint8)
    t = EncoderTokens(net).tokens(Frame(frame_id=0, timestamp=0.0, rgb=rgb))
    assert t.shape == (6, 64) and torch.isfinite(t).all()


def test_map_cache_copies_only_changed_keyframes():
    from backend.backend import _MapCache

    frames, pred, store, K, kfs = _tracked()
    cache = _MapCache()
    n = len(store)

    def fresh():
        return (torch.stack([store[i].X.reshape(-1, 3) for i in range(n)]).float(),
                torch.stack([store[i].average_conf().reshape(-1) for i in range(n)]).float())

    def check():
        pts, cf = cache.update(store, n, device=torch.device("cpu"), dtype=torch.float32)
        ref_p, ref_c = fresh()
        assert torch.equal(pts, ref_p) and torch.equal(cf, ref_c)

    check()
    assert cache.n_copied == n
    check()
    assert cache.n_copied == n  # nothing changed: nothing copied
    store[1].X.mul_(1.5)  # fused in place
    check()
    assert cache.n_copied == n + 1
    store[0].C = store[0].C * 2.0  # replaced
    check()
    assert cache.n_copied == n + 2
    store[2].N += 1  # average confidence changes with the fusion count
    check()
    assert cache.n_copied == n + 3
    # Growing past the buffer keeps what was copied.
    cap = cache.points.shape[0]
    more = [store[i % n] for i in range(cap + 3)]
    pts, _ = cache.update(more, len(more), device=torch.device("cpu"), dtype=torch.float32)
    assert pts.shape[0] == cap + 3 and cache.points.shape[0] >= cap + 3
    assert torch.equal(pts[cap + 2], store[(cap + 2) % n].X.reshape(-1, 3).float())


def test_chunk_size_is_chosen_per_device():
    """A CPU solve keeps its cache-sized chunks; a CUDA solve takes chunks of ``cuda_chunk_pixels`` (many fewer kernel
    launches per iteration); the layout a solve builds uses the device's size."""
    from backend.config import SolverConfig

    cfg = SolverConfig()
    assert cfg.chunk_pixels_for("cpu") == cfg.chunk_pixels == 8192
    assert cfg.chunk_pixels_for(torch.device("cpu")) == 8192
    assert cfg.chunk_pixels_for("cuda") == cfg.chunk_pixels_for("cuda:1") == cfg.cuda_chunk_pixels
    assert cfg.cuda_chunk_pixels >= 32 * cfg.chunk_pixels
    assert SolverConfig(cuda_chunk_pixels=4096).chunk_pixels_for(torch.device("cuda", 0)) == 4096
    with pytest.raises(BackendError):
        SolverConfig(cuda_chunk_pixels=0)
