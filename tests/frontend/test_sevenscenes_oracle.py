"""The frontend alone (no backend) on real 7-Scenes redkitchen data, driven by the oracle predictor.

The oracle gives each pair noisy pointmaps built from the Kinect depth and the ground-truth relative pose (depth
noise, per-pair scale error, pose error, dropout: see REALISTIC); the frontend must keep the all-frame ATE (Sim(3)
alignment, evo) within 3 cm over the 250 frames. Run at 128x96 with a 3x3 descriptor refinement (radius 1, one
level: it undoes the projective matcher's truncation to the lower integer pixel) to fit the CPU test budget.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evaluation.trajectory import evaluate_arrays
from frontend.config import FrontendConfig, MatchingConfig
from frontend.predictor import OracleConfig, OraclePredictor
from frontend.prepare import prepare_frame
from frontend.sources import open_source
from frontend.tracker import Tracker

SIZE = (128, 96)
REALISTIC = OracleConfig(depth_noise=0.01, scale_error=0.02, dropout=0.05, rot_noise_deg=0.1, trans_noise=0.002,
                         desc_wavelength=1.0)


@pytest.mark.slow
def test_redkitchen_oracle_ate_within_3cm(shared_dir):
    src = open_source(shared_dir / "data" / "7scenes_redkitchen")
    frames, K = [], None
    for rec in src:
        f, K = prepare_frame(rec, size=SIZE)
        frames.append(f)
    assert len(frames) == 250 and K is not None
    tr = Tracker(OraclePredictor(K, config=REALISTIC), intrinsics=K,
                 config=FrontendConfig(matching=MatchingConfig(radius=1, dilation_max=1)))
    lost = sum(tr.step(f).lost for f in frames)
    assert lost == 0
    ids, ts, est = tr.trajectory()
    assert len(ids) == 250
    gt = torch.stack([frames[i].T_WC_gt for i in ids])
    m = evaluate_arrays(np.array(ts), gt[:, :7].numpy(), np.array(ts), est[:, :7].numpy(), align="sim3")
    assert m.ate_rmse <= 0.03, m.summary()
    assert len(tr.keyframes) >= 3
