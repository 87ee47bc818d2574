"""The tracking-with-tuning harness (domain-shift experiment) and its prompt-aware predictor."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import model
from tuner.config import TuningConfig
from tuner.swap import PromptVersion
from tuner.tracking_run import PromptedPredictor, load_sequence, track_with_tuning


@pytest.fixture(scope="module")
def net() -> model.MASt3R:
    torch.manual_seed(0)
    return model.MASt3R(model.get_preset("test-small")).eval()


@pytest.fixture(scope="module")
def kitchen(shared_dir: Path):  # noqa: ANN201
    return load_sequence(shared_dir / "data" / "7scenes_redkitchen", size=(64, 48), stride=8, max_frames=4)


def test_load_sequence_keeps_image_depth_and_intrinsics_consistent(kitchen) -> None:  # noqa: ANN001
    frames, K = kitchen
    assert len(frames) == 4 and K is not None and (K.width, K.height) == (64, 48)
    f = frames[0]
    assert tuple(f.rgb.shape) == (48, 64, 3) and tuple(f.img.shape) == (3, 48, 64)
    assert tuple(f.depth.shape) == (48, 64) and float(f.depth.max()) > 0.3 and f.T_WC_gt.shape == (8,)


def test_predictor_uses_the_prompt_and_drops_stale_features(net: model.MASt3R, kitchen) -> None:  # noqa: ANN001
    frames, _ = kitchen
    zero = PromptVersion.snapshot(net.new_prompt(32), version=0)
    pred = PromptedPredictor(net, prompt=zero)
    a, b = pred.pair(frames[0], frames[1])
    assert a.X.shape == (48 * 64, 3) and b.C.shape == (48 * 64,) and a.D.shape[0] == 48 * 64
    p = PromptVersion.snapshot(torch.randn(net.new_prompt(32).shape) * 0.5, version=1)
    pred.set_prompt(p)
    a2, _ = pred.pair(frames[0], frames[1])
    assert not torch.allclose(a.X, a2.X)  # re-encoded with the new prompt, not served from the cache
    with torch.no_grad():
        ref, _ = net.pair(frames[0].img[None], frames[1].img[None], prompt=p.prompt)
    assert torch.allclose(a2.X, ref.pts3d[0].reshape(-1, 3), atol=1e-5)
    m = pred.mono(frames[2])
    assert m.X.shape == (48 * 64, 3)


def test_tracking_run_reports_a_lost_untrained_network_without_failing(net: model.MASt3R, kitchen) -> None:  # noqa: ANN001
    frames, K = kitchen
    res = track_with_tuning(net, frames, config=TuningConfig(iters_per_keyframe=1), intrinsics=K)
    assert res.frames >= 1 and res.tracked >= 1 and res.keyframes >= 1 and res.mode == "full"
    if res.tracked < 3:  # random weights rarely track; the metrics are then undefined, not made up
        assert math.isnan(res.ate_rmse) and math.isnan(res.accuracy)
    assert res.tuning and res.tuning[0]["skipped"] == "first keyframe"
