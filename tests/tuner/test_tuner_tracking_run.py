"""The tracking-with-tuning harness (domain-shift experiment) on the frontend's network adapter with a prompt."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import model
from frontend.network import NetworkPredictor
from tests.frontend.predictor_doubles import VersionRecordingOracle
from tuner.config import TuningConfig
from tuner.swap import PromptVersion
from tuner.tracking_run import load_sequence, track_with_tuning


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
    pred = NetworkPredictor(net, prompt=zero.prompt, prompt_version=zero.version, cache_size=8, output_device="cpu")
    a, b = pred.pair(frames[0], frames[1])
    assert a.X.shape == (48 * 64, 3) and b.C.shape == (48 * 64,) and a.D.shape[0] == 48 * 64
    p = PromptVersion.snapshot(torch.randn(net.new_prompt(32).shape) * 0.5, version=1)
    pred.set_prompt(p.prompt, p.version)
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
    # random weights: the first frame starts the map (one keyframe), the second is lost and ends the run
    assert (res.frames, res.tracked, res.keyframes, res.mode) == (2, 1, 1, "full")
    # with fewer than 3 tracked frames the metrics are undefined, reported as NaN, never made up
    assert math.isnan(res.ate_rmse) and math.isnan(res.accuracy)
    # the only keyframe is the first one: nothing to tune on, no prompt published
    assert [t["skipped"] for t in res.tuning] == ["first keyframe"] and res.prompt_version == 0
    assert not any(t["published"] for t in res.tuning)


def test_keyframes_drive_the_tuner_and_versions_change_only_between_frames(net: model.MASt3R,
                                                                           shared_dir: Path) -> None:
    from frontend.config import FrontendConfig, TrackingConfig

    frames, K = load_sequence(shared_dir / "data" / "7scenes_redkitchen", size=(64, 48), stride=6, max_frames=8)
    pred = VersionRecordingOracle(K)
    fc = FrontendConfig(tracking=TrackingConfig(match_frac_thresh=0.9))  # frequent keyframes
    res = track_with_tuning(net, frames, config=TuningConfig(iters_per_keyframe=1), intrinsics=K,
                            frontend_config=fc, predictor=pred)
    assert res.tracked == res.frames == 8 and res.keyframes >= 3
    published = [s["version"] for s in res.tuning if s["published"]]
    assert published == list(range(1, res.keyframes))  # one version per keyframe after the first
    assert res.prompt_version == published[-1]
    versions_by_frame: dict[int, set[int]] = {}
    for fid, v in pred.calls:
        versions_by_frame.setdefault(fid, set()).add(v)
    assert all(len(v) == 1 for v in versions_by_frame.values())  # one version per frame
    assert math.isfinite(res.ate_rmse) and res.ate_rmse < 0.05  # oracle geometry: the metrics are computed
    assert math.isfinite(res.accuracy) and res.accuracy < 0.05
