"""Tracking with online prompt tuning in one process, and its evaluation (trajectory error, map Accuracy).

This is the harness of the domain-shift experiment (tuning ``full`` against ``off``, with the ``local`` and
``global`` ablations): the frontend tracker (``frontend.tracker.Tracker``, no backend) runs on the frontend's
network adapter (``frontend.network.NetworkPredictor``, which uses the prompt); every new keyframe K^l hands the
now complete fused pointmap of K^(l-1) and K^l's image to a ``PromptTuner`` whose update runs synchronously
(Algorithm 1, inline); the new prompt version is swapped in before the next frame, and the predictor drops its
cached encoder features (they depend on the prompt).

Evaluation: ATE RMSE of the tracked frames after Sim(3) alignment to the ground truth (``evaluation.trajectory``),
and Accuracy (``evaluation.reconstruction``) of the keyframe map (canonical points with average confidence >=
``conf_threshold``, moved to the world by the keyframe poses, then Sim(3)-aligned to the ground truth by Umeyama
on the keyframes' pixel correspondences) against the ground-truth cloud back-projected from the sequence's depth
maps and poses. The run stops at the first lost frame
(no relocalisation without the backend), like the training package's tracking check.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
import torch

from evaluation.reconstruction import reconstruction_metrics
from evaluation.trajectory import evaluate_arrays
from frontend.keyframes import Frame
from frontend.loop import rigid_trajectory, track_frames
from frontend.network import NetworkPredictor
from frontend.sources import open_source
from frontend.tracker import FrameResult, Tracker
from geometry import sim3
from geometry.align import umeyama
from geometry.camera import depth_to_points
from geometry.host import to_numpy
from model import normalize_rgb, preprocess_image
from tuner.config import TunerError, TuningConfig
from tuner.swap import PromptVersion, TrackerPrompt
from tuner.tuner import PromptTuner


@dataclass
class TunedTrackingResult:
    """Outcome of ``track_with_tuning`` (metres where the ground truth is metric)."""

    mode: str
    frames: int
    """Frames fed to the tracker."""
    tracked: int
    """Frames with a pose (up to the first lost one)."""
    keyframes: int
    ate_rmse: float
    """ATE RMSE after Sim(3) alignment (NaN with fewer than 3 tracked frames)."""
    accuracy: float
    """Map Accuracy against the ground-truth cloud (NaN without depth / intrinsics or with no map points)."""
    prompt_version: int
    """Last prompt version in use."""
    tracking_s: float
    """Wall time of the tracker steps."""
    tuning_s: float
    """Wall time of the tuner updates (inline, so it adds to the run time)."""
    tuning: list[dict] = field(default_factory=list)
    """Per-keyframe tuner statistics."""

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)


def _gt_cloud(frames: Sequence, intrinsics, *, every: int, max_points: int, seed: int) -> np.ndarray:  # noqa: ANN001

    pts = []
    for f in frames[::every]:
        if f.depth is None or f.T_WC_gt is None:
            continue
        P = depth_to_points(f.depth.float(), intrinsics).reshape(-1, 3)
        P = P[f.depth.reshape(-1) > 0].double()
        pts.append(to_numpy(sim3.act(f.T_WC_gt.double(), P)))
    if not pts:
        return np.zeros((0, 3))
    cloud = np.concatenate(pts)
    if len(cloud) > max_points:
        cloud = cloud[np.random.default_rng(seed).choice(len(cloud), max_points, replace=False)]
    return cloud


def _map_accuracy(tracker, frames: Sequence, intrinsics, *, conf_threshold: float, threshold: float,  # noqa: ANN001
                  max_points: int, seed: int) -> float:
    """Accuracy of the keyframe map after a Sim(3) alignment (Umeyama) of its points to the ground truth.

    The alignment uses the dense pixel correspondences of the keyframes (estimated world point of pixel z against
    its depth back-projected with the ground-truth pose): camera centres alone leave the rotation about a nearly
    straight path undetermined. NaN when the keyframes have no depth or ground-truth pose."""
    est, ref = [], []
    for i in range(len(tracker.keyframes)):
        kf = tracker.keyframes[i]
        if kf.depth is None or kf.T_WC_gt is None:
            continue
        keep = kf.average_conf() >= conf_threshold
        est.append(sim3.act(kf.T_WC.double(), kf.X.double())[keep])
        gt = sim3.act(kf.T_WC_gt.double(), depth_to_points(kf.depth.double(), intrinsics).reshape(-1, 3))
        ref.append(torch.where((kf.depth.reshape(-1) > 0)[:, None], gt, torch.nan)[keep])
    if not est:
        return float("nan")
    est_all, ref_all = torch.cat(est), torch.cat(ref)
    ok = torch.isfinite(ref_all).all(-1) & torch.isfinite(est_all).all(-1)
    if int(ok.sum()) < 3:
        return float("nan")
    try:
        R, t, s = umeyama(est_all[ok], ref_all[ok])
    except ValueError:
        return float("nan")
    world = to_numpy(s * est_all @ R.T + t)
    cloud = _gt_cloud(frames, intrinsics, every=max(1, len(frames) // 20), max_points=max_points, seed=seed)
    if len(cloud) == 0:
        return float("nan")
    return float(reconstruction_metrics(world, cloud, threshold=threshold).accuracy)


def track_with_tuning(net: torch.nn.Module, frames: Sequence, *, config: TuningConfig, intrinsics=None,  # noqa: ANN001
                      frontend_config=None, initial: PromptVersion | None = None,  # noqa: ANN001
                      conf_threshold: float = 1.5, accuracy_threshold: float = 0.5,
                      max_map_points: int = 200_000, seed: int = 0,
                      predictor=None) -> TunedTrackingResult:  # noqa: ANN001
    """Track ``frames`` (``frontend.keyframes.Frame``, ground-truth ``T_WC_gt`` and ``depth`` for the metrics) with
    prompt tuning in ``config.mode`` (``off`` = the untuned baseline); see the module docstring.

    ``predictor`` replaces the ``frontend.network.NetworkPredictor`` on ``net`` (it must have ``mono``, ``pair`` and
    ``set_prompt(prompt, version)``); the tuner always uses ``net``. Meant for diagnostics and tests."""
    if len(frames) < 2:
        raise TunerError("track_with_tuning needs at least two frames")
    tuner = PromptTuner(net, config=config, initial=initial)
    if predictor is None:
        predictor = NetworkPredictor(net, prompt=tuner.latest.prompt, prompt_version=tuner.latest.version,
                                     cache_size=8, output_device="cpu")
    tracker = Tracker(predictor, config=frontend_config, intrinsics=intrinsics)
    state = TrackerPrompt(tuner.latest)

    def tune(tracker: Tracker, res: FrameResult) -> None:
        store = tracker.keyframes
        k = res.kf_index
        h, w = store[k].shape
        if k >= 1:  # K^(k-1) is complete now
            prev = store[k - 1]
            tuner.update_pointmap(kf_id=k - 1, pts=prev.X.reshape(h, w, 3), conf=prev.C.reshape(h, w))
        kf = store[k]
        tuner.add_keyframe(kf_id=k, image=kf.img, pts=kf.X.reshape(h, w, 3), conf=kf.C.reshape(h, w))
        tuner.step()
        state.offer(tuner.latest)  # swapped in by the loop before the next frame

    run = track_frames(tracker, frames, on_keyframe=tune, prompt=state)
    n = run.frames
    ts, est = rigid_trajectory(tracker)  # rotation + centre; the scale is aligned
    ate = acc = float("nan")
    gt = [(float(f.timestamp), to_numpy(sim3.to_matrix(f.T_WC_gt.double()))) for f in frames[:n]
          if f.T_WC_gt is not None]
    if len(ts) >= 3 and len(gt) >= 3:
        m = evaluate_arrays(np.array([g[0] for g in gt]), np.stack([g[1] for g in gt]), np.asarray(ts), est,
                            align="sim3")
        ate = m.ate_rmse
        if intrinsics is not None:
            acc = _map_accuracy(tracker, frames[:n], intrinsics, conf_threshold=conf_threshold,
                                threshold=accuracy_threshold, max_points=max_map_points, seed=seed)
    return TunedTrackingResult(mode=config.effective_mode, frames=n, tracked=len(ts), keyframes=len(tracker.keyframes),
                               ate_rmse=float(ate), accuracy=float(acc), prompt_version=state.current.version,
                               tracking_s=run.tracking_s, tuning_s=run.between_s,
                               tuning=[s.as_dict() for s in tuner.history])


def load_sequence(path, *, size: int | tuple[int, int], stride: int = 1,  # noqa: ANN001, ANN201
                  max_frames: int | None = None):
    """Frames of a dataset folder (``frontend.sources.open_source``) at network size, with depth and intrinsics
    resized and cropped the same way as the image: ``size`` 512 or 224 uses ``model.preprocess_image``; a
    ``(width, height)`` pair (multiples of 16) resizes directly, without cropping (small test resolutions).
    Returns ``(frames, intrinsics)`` (intrinsics None when the source has none)."""

    frames, K = [], None
    for rec in open_source(path, stride=stride, max_frames=max_frames):
        if isinstance(size, tuple):
            w, h = size
            rgb = cv2.resize(rec.rgb, (w, h), interpolation=cv2.INTER_AREA)
            img, rh, rw, left, top = normalize_rgb(rgb)[0], h, w, 0, 0
            k = None if rec.intrinsics is None else rec.intrinsics.resized(width=w, height=h)
        else:
            pre = preprocess_image(rec.rgb, size=size, intrinsics=rec.intrinsics)
            rgb, img, k = pre.rgb, pre.img[0], pre.intrinsics
            (rh, rw), (left, top), (h, w) = pre.resized_shape, pre.crop_offset, pre.true_shape
        depth = None
        if rec.depth is not None:
            d = cv2.resize(rec.depth.astype(np.float32), (rw, rh), interpolation=cv2.INTER_NEAREST)
            depth = torch.from_numpy(np.ascontiguousarray(d[top:top + h, left:left + w]))
        T = None if rec.T_world_cam is None else sim3.from_matrix(torch.as_tensor(rec.T_world_cam, dtype=torch.float64))
        frames.append(Frame(frame_id=len(frames), timestamp=float(rec.timestamp),
                            rgb=torch.from_numpy(np.ascontiguousarray(rgb)), img=img, depth=depth, T_WC_gt=T))
        K = k if k is not None else K
    return frames, K
