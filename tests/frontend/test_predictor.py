"""The oracle predictor: geometry from depth + ground truth, and its noise model."""

from __future__ import annotations

import pytest
import torch

from frontend.errors import FrontendError
from frontend.keyframes import Frame
from frontend.predictor import OracleConfig, OraclePredictor, Predictor
from frontend.synthetic import default_intrinsics, render_depth
from geometry import sim3
from geometry.rays import backproject_depth

W, H = 40, 30
D = torch.float64
K = default_intrinsics(W, H)


def _frame(i: int, xi: list[float]) -> Frame:
    T = sim3.exp(torch.tensor(xi, dtype=D))
    return Frame(frame_id=i, timestamp=float(i), rgb=torch.zeros(H, W, 3, dtype=torch.uint8),
                 depth=render_depth(K, T).float(), T_WC_gt=T)


F1 = _frame(0, [0, 0, 0, 0, 0, 0, 0])
F2 = _frame(1, [0.1, -0.05, 0.02, 0.02, 0.05, -0.01, 0])


def test_noise_free_pair_is_exact_geometry():
    orc = OraclePredictor(K, config=OracleConfig(depth_noise=0.0))
    assert isinstance(orc, Predictor)
    p1, p2 = orc.pair(F1, F2)
    X1 = backproject_depth(F1.depth.double(), K)
    X21 = sim3.act(sim3.relative(F1.T_WC_gt, F2.T_WC_gt), backproject_depth(F2.depth.double(), K))
    torch.testing.assert_close(p1.X, X1.float(), atol=1e-5, rtol=0)
    torch.testing.assert_close(p2.X, X21.float(), atol=1e-5, rtol=0)
    assert p1.D.shape == (W * H, 24)
    torch.testing.assert_close(p1.D.norm(dim=-1), torch.ones(W * H))
    assert (p1.C == 10.0).all() and (p2.Q == 10.0).all()
    # Descriptors describe world points: the same world point seen in both views has the same descriptor.
    m = orc.mono(F1)
    torch.testing.assert_close(m.X, p1.X)


def test_noise_is_reproducible_and_scaled():
    cfg = OracleConfig(depth_noise=0.02, scale_error=0.1, seed=3)
    a1, a2 = OraclePredictor(K, config=cfg).pair(F1, F2)
    b1, b2 = OraclePredictor(K, config=cfg).pair(F1, F2)
    assert torch.equal(a1.X, b1.X) and torch.equal(a2.X, b2.X)
    # Both views of a pair share one scale: the ratio of depths to truth has the same median in both views.
    s1 = (a1.X[:, 2] / F1.depth.reshape(-1)).median()
    exact2 = sim3.act(sim3.relative(F1.T_WC_gt, F2.T_WC_gt), backproject_depth(F2.depth.double(), K))
    s2 = (a2.X.norm(dim=-1) / exact2.norm(dim=-1).float()).median()
    assert abs(float(s1) - float(s2)) < 0.01
    assert abs(float(s1) - 1.0) > 1e-3  # a scale error was applied
    rel = (a1.X[:, 2] / s1 / F1.depth.reshape(-1) - 1).std()
    assert 0.01 < float(rel) < 0.03


def test_dropout_and_missing_depth_get_no_confidence():
    depth = F1.depth.clone()
    depth[:5] = 0.0
    f = Frame(frame_id=7, timestamp=0.0, rgb=F1.rgb, depth=depth, T_WC_gt=F1.T_WC_gt)
    p = OraclePredictor(K, config=OracleConfig(dropout=0.3)).mono(f)
    holes = (depth.reshape(-1) == 0)
    assert (p.C[holes] == 1.0).all() and (p.Q[holes] == 0.0).all()
    assert torch.isfinite(p.X).all() and (p.X[:, 2] > 0).all()
    dropped = (p.Q[~holes] == 0).float().mean()
    assert 0.2 < float(dropped) < 0.4


def test_pose_noise_moves_view2_only():
    clean = OraclePredictor(K, config=OracleConfig(depth_noise=0.0)).pair(F1, F2)
    noisy = OraclePredictor(K, config=OracleConfig(depth_noise=0.0, rot_noise_deg=1.0)).pair(F1, F2)
    assert torch.equal(clean[0].X, noisy[0].X)
    assert (clean[1].X - noisy[1].X).norm(dim=-1).mean() > 1e-3


def test_missing_inputs_raise():
    f = Frame(frame_id=0, timestamp=0.0, rgb=torch.zeros(H, W, 3, dtype=torch.uint8))
    with pytest.raises(FrontendError, match="no depth"):
        OraclePredictor(K).mono(f)
    g = Frame(frame_id=0, timestamp=0.0, rgb=torch.zeros(H, W, 3, dtype=torch.uint8),
              depth=torch.ones(H + 1, W), T_WC_gt=sim3.identity(dtype=D))
    with pytest.raises(FrontendError, match="resize depth"):
        OraclePredictor(K).mono(g)
    with pytest.raises(FrontendError, match="dropout"):
        OracleConfig(dropout=1.0)


def test_cached_views_give_the_predictions_of_a_fresh_oracle(monkeypatch):
    """A tracker pairs every frame with one keyframe: the keyframe's noise-free part (filled depth, descriptors) is
    computed once, and the predictions are those of an oracle that computes everything afresh."""
    import frontend.predictor as fp

    calls = []
    real = fp.fourier_descriptors
    monkeypatch.setattr(fp, "fourier_descriptors", lambda *a, **k: calls.append(1) or real(*a, **k))
    F3 = _frame(2, [0.2, -0.1, 0.0, 0.0, 0.08, 0.0, 0])
    for cfg in (OracleConfig(), OracleConfig(dropout=0.2, point_noise=0.01, depth_noise=0.02, seed=5)):
        calls.clear()
        cached = OraclePredictor(K, config=cfg)
        got = [cached.pair(F2, F1), cached.pair(F3, F1), cached.mono(F3), cached.pair(F3, F1)]
        assert len(calls) == 3  # F1, F2, F3 once each
        for g, (a, b) in zip(got, [(F2, F1), (F3, F1), (F3, None), (F3, F1)], strict=True):
            fresh = OraclePredictor(K, config=cfg)
            exp = fresh.pair(a, b) if b is not None else (fresh.mono(a),)
            for p, q in zip(g if isinstance(g, tuple) else (g,), exp, strict=True):
                for name in ("X", "C", "D", "Q"):
                    assert torch.equal(getattr(p, name), getattr(q, name)), name
