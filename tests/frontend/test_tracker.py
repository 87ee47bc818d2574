"""The Tracker component on synthetic sequences with the oracle predictor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from evaluation.trajectory import evaluate_arrays
from frontend.config import FrontendConfig, MatchingConfig
from frontend.errors import FrontendError
from frontend.keyframes import Frame
from frontend.predictor import OracleConfig, OraclePredictor, Prediction
from frontend.synthetic import default_intrinsics, render_depth
from frontend.tracker import Tracker, TrackerMode
from geometry import sim3

W, H = 128, 96
K = default_intrinsics(W, H)
D = torch.float64
REALISTIC = OracleConfig(depth_noise=0.01, scale_error=0.02, dropout=0.05, rot_noise_deg=0.1, trans_noise=0.002,
                         desc_wavelength=1.0)


def _sequence(n: int) -> list[Frame]:
    frames = []
    for i in range(n):
        a = i / n
        xi = torch.tensor([2.0 * a, 0.15 * math.sin(3 * a), 0.1 * a, 0.05 * math.sin(2 * a), 0.12 * a, 0.02 * a, 0.0],
                          dtype=D)
        T = sim3.exp(xi)
        frames.append(Frame(frame_id=i, timestamp=float(i), rgb=torch.zeros(H, W, 3, dtype=torch.uint8),
                            depth=render_depth(K, T).float(), T_WC_gt=T))
    return frames


FRAMES = _sequence(12)
LIGHT = FrontendConfig(matching=MatchingConfig(radius=1, dilation_max=1))


def _ate(tracker: Tracker) -> tuple[float, float]:
    ids, ts, est = tracker.trajectory()
    gt = torch.stack([FRAMES[i].T_WC_gt for i in ids])
    m = evaluate_arrays(np.array(ts), gt[:, :7].numpy(), np.array(ts), est[:, :7].numpy(), align="sim3")
    length = float((gt[1:, :3] - gt[:-1, :3]).norm(dim=-1).sum())
    return m.ate_rmse, length


@pytest.mark.parametrize("calib", [False, True])
def test_synthetic_ate_below_one_percent_of_length(calib):
    # Ray mode runs the default matcher; calibrated mode a one-level 3x3 refinement (to keep the test short).
    matching = MatchingConfig(radius=1, dilation_max=1) if calib else MatchingConfig()
    tr = Tracker(OraclePredictor(K, config=REALISTIC), config=FrontendConfig(use_calib=calib, matching=matching),
                 intrinsics=K)
    results = [tr.step(f) for f in FRAMES]
    assert results[0].new_keyframe and all(not r.lost for r in results)
    assert len(tr.keyframes) >= 2  # the camera moves far enough to need new keyframes
    ate, length = _ate(tr)
    assert length > 1.8
    assert ate <= 0.01 * length, (ate, length)


def test_trajectory_follows_moved_keyframes():
    tr = Tracker(OraclePredictor(K, config=OracleConfig(desc_wavelength=1.0)), intrinsics=K, config=LIGHT)
    for f in FRAMES[:8]:
        tr.step(f)
    ids, _, before = tr.trajectory()
    assert ids == list(range(8))
    G = sim3.exp(torch.tensor([0.3, -0.2, 0.1, 0.1, 0.2, -0.3, 0.2], dtype=D))
    n = len(tr.keyframes)
    tr.keyframes.set_poses(list(range(n)), sim3.compose(G, tr.keyframes.poses()))
    _, _, after = tr.trajectory()
    torch.testing.assert_close(sim3.to_matrix(after), sim3.to_matrix(sim3.compose(G, before)), atol=1e-9, rtol=0)


class _Blind:
    """Wraps a predictor; after `fail_from` every pair has zero descriptor confidence (nothing matches)."""

    def __init__(self, inner, fail_from: int) -> None:
        self.inner, self.fail_from = inner, fail_from

    def mono(self, view):
        return self.inner.mono(view)

    def pair(self, a, b):
        p1, p2 = self.inner.pair(a, b)
        if a.frame_id >= self.fail_from:
            p1 = Prediction(X=p1.X, C=p1.C, D=p1.D, Q=torch.zeros_like(p1.Q))
        return p1, p2


def test_lost_tracking_asks_for_relocalisation_and_resumes():
    pred = _Blind(OraclePredictor(K, config=OracleConfig(desc_wavelength=1.0)), fail_from=3)
    tr = Tracker(pred, intrinsics=K, config=LIGHT)
    out = [tr.step(f) for f in FRAMES[:5]]
    assert [r.lost for r in out] == [False, False, False, True, True]
    assert tr.mode is TrackerMode.RELOC
    frame, state = tr.reloc_candidate()
    assert frame.frame_id == 4 and state.X.shape == (W * H, 3)
    # What a backend does on success: add the lost frame as a keyframe, then tell the tracker.
    from frontend.keyframes import Keyframe

    idx = tr.keyframes.append(Keyframe.from_frame(frame, T_WC=out[2].T_WC, state=state))
    tr.relocalized(idx)
    pred.fail_from = 10**9
    r = tr.step(FRAMES[5])
    assert tr.mode is TrackerMode.TRACKING and not r.lost and r.kf_index == idx
    ids, _, _ = tr.trajectory()
    assert 3 not in ids and 4 in ids and 5 in ids


def test_frame_size_must_match_intrinsics():
    tr = Tracker(OraclePredictor(K), intrinsics=K)
    bad = Frame(frame_id=0, timestamp=0.0, rgb=torch.zeros(H + 1, W, 3, dtype=torch.uint8))
    with pytest.raises(FrontendError, match="intrinsics"):
        tr.step(bad)
    with pytest.raises(FrontendError, match="use_calib"):
        Tracker(OraclePredictor(K), config=FrontendConfig(use_calib=True))


def test_subsampled_tracking_and_half_precision_refinement_keep_the_synthetic_ate():
    """The speed options (TrackingConfig.subsample, MatchingConfig.refine_precision) through the whole tracker."""
    from frontend.config import TrackingConfig

    cfg = FrontendConfig(matching=MatchingConfig(radius=1, dilation_max=2, refine_precision="float16"),
                         tracking=TrackingConfig(subsample=3))
    tr = Tracker(OraclePredictor(K, config=REALISTIC), config=cfg, intrinsics=K)
    results = [tr.step(f) for f in FRAMES]
    assert all(not r.lost for r in results) and len(tr.keyframes) >= 2
    assert tr._sample is not None and int(tr._sample.sum()) == 32 * 43
    ate, length = _ate(tr)
    assert ate <= 0.01 * length, (ate, length)
