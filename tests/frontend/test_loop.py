"""The single-process tracking loop (frontend.loop) on a synthetic sequence with the oracle predictor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from frontend.config import FrontendConfig, MatchingConfig, TrackingConfig
from frontend.errors import FrontendError
from frontend.keyframes import Frame
from frontend.loop import rigid_trajectory, track_frames
from frontend.predictor import OracleConfig, OraclePredictor, Prediction
from frontend.synthetic import default_intrinsics, render_depth
from frontend.tracker import Tracker
from geometry import sim3
from model.prompt_version import PromptVersion, TrackerPrompt
from tests.frontend.predictor_doubles import VersionRecordingOracle

W, H = 64, 48
K = default_intrinsics(W, H)
# light matching, and a keyframe rule that fires often on this short sequence
CFG = FrontendConfig(matching=MatchingConfig(radius=1, dilation_max=1), tracking=TrackingConfig(match_frac_thresh=0.9))


def _sequence(n: int) -> list[Frame]:
    frames = []
    for i in range(n):
        a = i / n
        xi = torch.tensor([1.5 * a, 0.1 * math.sin(3 * a), 0.1 * a, 0.05 * math.sin(2 * a), 0.1 * a, 0.02 * a, 0.0],
                          dtype=torch.float64)
        T = sim3.exp(xi)
        frames.append(Frame(frame_id=i, timestamp=float(i), rgb=torch.zeros(H, W, 3, dtype=torch.uint8),
                            depth=render_depth(K, T).float(), T_WC_gt=T))
    return frames


FRAMES = _sequence(8)


def _oracle() -> OraclePredictor:
    return OraclePredictor(K, config=OracleConfig(desc_wavelength=1.0))


class _Counting:
    """An iterable over frames that counts how many were read."""

    def __init__(self, frames: list[Frame]) -> None:
        self.frames, self.read = frames, 0

    def __iter__(self):  # noqa: ANN204
        for f in self.frames:
            self.read += 1
            yield f


class _BlindFrom:
    """The oracle until frame ``fail_from``; from there no pair has a confident match (the frame is lost)."""

    def __init__(self, fail_from: int) -> None:
        self.inner, self.fail_from = _oracle(), fail_from

    def mono(self, view):  # noqa: ANN001, ANN201
        return self.inner.mono(view)

    def pair(self, a, b):  # noqa: ANN001, ANN201
        p1, p2 = self.inner.pair(a, b)
        if a.frame_id >= self.fail_from:
            p1 = Prediction(X=p1.X, C=p1.C, D=p1.D, Q=torch.zeros_like(p1.Q))
        return p1, p2


def test_the_loop_is_the_tracker_stepped_frame_by_frame_with_a_hook_per_keyframe() -> None:
    seen: list[tuple[int, int]] = []
    tracker = Tracker(_oracle(), config=CFG, intrinsics=K)
    run = track_frames(tracker, FRAMES, on_keyframe=lambda tr, res: seen.append((res.kf_index, len(tr.keyframes))))
    assert (run.frames, run.lost) == (8, False)
    assert len(tracker.keyframes) >= 3  # the rule fires several times
    # one call per keyframe, in order, right after the frame that made it
    assert seen == [(k, k + 1) for k in range(len(tracker.keyframes))]
    assert run.seconds >= run.tracking_s + run.between_s >= 0
    by_hand = Tracker(_oracle(), config=CFG, intrinsics=K)
    for f in FRAMES:
        by_hand.step(f)
    ids, _, T = tracker.trajectory()
    ids_ref, _, T_ref = by_hand.trajectory()
    assert ids == ids_ref == list(range(8)) and torch.equal(T, T_ref)


def test_the_loop_stops_at_the_first_lost_frame_and_reads_no_further() -> None:
    frames = _Counting(FRAMES)
    tracker = Tracker(_BlindFrom(3), config=CFG, intrinsics=K)
    run = track_frames(tracker, frames)
    assert (run.frames, run.lost, frames.read) == (4, True, 4)  # frames 0-2 tracked, frame 3 lost: the run ends
    assert tracker.trajectory()[0] == [0, 1, 2]
    frames = _Counting(FRAMES)
    run = track_frames(Tracker(_oracle(), config=CFG, intrinsics=K), frames, max_frames=2)
    assert (run.frames, run.lost, frames.read) == (2, False, 2)
    with pytest.raises(FrontendError, match="max_frames"):
        track_frames(Tracker(_oracle(), intrinsics=K), FRAMES, max_frames=-1)


def test_a_prompt_offered_at_a_keyframe_is_swapped_in_before_the_next_frame() -> None:
    pred = VersionRecordingOracle(K, config=OracleConfig(desc_wavelength=1.0), prompt_shape=(2, 3, 4))
    state = TrackerPrompt(PromptVersion.snapshot(torch.zeros(2, 3, 4), version=0))
    offered: list[tuple[int, int]] = []  # (frame id of the keyframe, version offered)

    def hook(tracker: Tracker, res) -> None:  # noqa: ANN001
        assert not state.in_frame  # between frames
        v = state.current.version + 1
        state.offer(PromptVersion.snapshot(torch.full((2, 3, 4), float(v)), version=v))
        offered.append((res.frame_id, v))

    run = track_frames(Tracker(pred, config=CFG, intrinsics=K), FRAMES, on_keyframe=hook, prompt=state)
    assert run.frames == 8 and len(offered) >= 3
    versions: dict[int, set[int]] = {}
    for fid, v in pred.calls:
        versions.setdefault(fid, set()).add(v)
    assert all(len(v) == 1 for v in versions.values())  # one version per frame
    for fid, v in offered:  # the frame after each keyframe is predicted with the version offered there
        if fid + 1 < 8:
            assert versions[fid + 1] == {v}
    assert state.current.version == offered[-1][1] and state.swaps == len(offered)


def test_rigid_trajectory_drops_the_scale_and_keeps_centre_and_rotation() -> None:
    tracker = Tracker(_oracle(), config=CFG, intrinsics=K)
    track_frames(tracker, FRAMES[:4])
    n = len(tracker.keyframes)
    # give the keyframes a scale, as a monocular run has
    tracker.keyframes.set_poses(list(range(n)), sim3.compose(
        sim3.exp(torch.tensor([0.1, 0.0, 0.0, 0.0, 0.2, 0.0, math.log(1.7)], dtype=torch.float64)),
        tracker.keyframes.poses()))
    ts, est = rigid_trajectory(tracker)
    _, ts_ref, T = tracker.trajectory()
    M = sim3.to_matrix(T).numpy()
    assert ts == ts_ref and est.shape == (4, 4, 4) and est.dtype == np.float64
    np.testing.assert_allclose(np.linalg.det(est[:, :3, :3]), 1.0, atol=1e-12)
    np.testing.assert_allclose(est[:, :3, 3], M[:, :3, 3])  # the centres
    np.testing.assert_allclose(est[:, :3, :3] * T[:, 7, None, None].numpy(), M[:, :3, :3], atol=1e-12)
    np.testing.assert_array_equal(est[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (4, 1)))
    empty = rigid_trajectory(Tracker(_oracle(), intrinsics=K))
    assert empty[0] == [] and empty[1].shape == (0, 4, 4)
