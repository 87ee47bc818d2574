"""Stage-2 check: does a network track? Run the frontend tracker (no backend) over a sequence and measure ATE.

A network is tracked through the frontend's adapter, ``frontend.network.NetworkPredictor`` (encoder features
cached per frame, one asymmetric decode per pair, the mono prediction = the image decoded against itself). The
trajectory error is evaluated with :mod:`evaluation.trajectory` (Sim(3) alignment) on the tracked frames and
reported as a percentage of the ground-truth trajectory length. Frames after a tracking failure are not tracked
(there is no relocalisation without the backend) and are counted as lost.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import yaml

from evaluation.trajectory import evaluate_arrays
from frontend.config import FrontendConfig
from frontend.keyframes import Frame
from frontend.loop import rigid_trajectory, track_frames
from frontend.predictor import OraclePredictor
from frontend.sources import open_source
from frontend.tracker import Tracker
from geometry import sim3
from geometry.camera import Intrinsics


@dataclass
class TrackResult:
    """Outcome of tracking one sequence."""

    frames: int
    """Frames fed to the tracker."""
    tracked: int
    """Frames with a pose (before the first failure)."""
    keyframes: int
    """Keyframes created."""
    ate_rmse: float
    """ATE RMSE of the tracked frames after Sim(3) alignment, metres (NaN if fewer than 3 tracked)."""
    length: float
    """Ground-truth trajectory length over the tracked frames, metres."""
    ate_pct: float
    """``100 * ate_rmse / length``."""
    seconds: float
    """Wall time of the tracking loop."""

    def as_dict(self) -> dict:
        """A JSON-ready dict."""
        return asdict(self)


def track_sequence(predictor, path: str | Path, *, max_frames: int | None = None,
                   intrinsics: Intrinsics | None = None, q_conf: float | None = None,
                   calibrated: bool = False) -> TrackResult:
    """Track the TUM-layout sequence at ``path`` (frames used at their stored resolution).

    ``q_conf`` overrides the tracker's match-quality gate (``TrackingConfig.Q_conf``, default 1.5): a diagnostic
    only (does the gate alone stop a network whose descriptor confidence is low?); stage-2 figures use the default.
    ``calibrated`` tracks with the sequence's intrinsics (``intrinsics``, else its ``calibration.yaml``). A network
    predictor's refinement settings (``refine_radius`` / ``refine_dilation_max`` of its config) are used, as the
    app's tracker does.
    """

    src = open_source(path)
    if calibrated and intrinsics is None:
        intrinsics = sequence_intrinsics(path)
    config = FrontendConfig(use_calib=calibrated)
    net = getattr(predictor, "net", None)
    if net is not None:
        config = replace(config, matching=config.matching.resolved(net.config))  # as the app does
    if q_conf is not None:
        config = replace(config, tracking=replace(config.tracking, Q_conf=q_conf))
    tracker = Tracker(predictor, intrinsics=intrinsics, config=config)
    gt_t, gt_T = [], []  # ground truth of the frames fed to the tracker

    def frames() -> Iterator[Frame]:
        for n, rec in enumerate(src):
            T_gt = torch.as_tensor(rec.T_world_cam, dtype=torch.float64) if rec.T_world_cam is not None else None
            if T_gt is not None:
                gt_t.append(float(rec.timestamp))
                gt_T.append(T_gt.numpy())
            yield Frame(frame_id=n, timestamp=float(rec.timestamp), rgb=torch.as_tensor(rec.rgb),
                        depth=torch.as_tensor(rec.depth) if rec.depth is not None else None,
                        T_WC_gt=sim3.from_matrix(T_gt) if T_gt is not None else None)

    run = track_frames(tracker, frames(), max_frames=max_frames)
    ts, est = rigid_trajectory(tracker)  # the Sim(3) scale dropped (centre and rotation kept), as trajectory files
    gt_t_arr, gt_T_arr = np.asarray(gt_t), np.asarray(gt_T)
    tracked_gt = gt_T_arr[: len(ts)]
    length = float(np.linalg.norm(np.diff(tracked_gt[:, :3, 3], axis=0), axis=1).sum()) if len(ts) > 1 else 0.0
    ate = float("nan")
    if len(ts) >= 3 and length > 0:
        ate = evaluate_arrays(gt_t_arr, gt_T_arr, np.asarray(ts), est, align="sim3").ate_rmse
    return TrackResult(frames=run.frames, tracked=len(ts), keyframes=len(tracker.keyframes), ate_rmse=ate,
                       length=length, ate_pct=100 * ate / length if length > 0 else float("nan"),
                       seconds=run.seconds)


def sequence_intrinsics(path: str | Path) -> Intrinsics:
    """The intrinsics of a synthetic sequence (its ``calibration.yaml``)."""
    cal = yaml.safe_load((Path(path) / "calibration.yaml").read_text())
    return Intrinsics(float(cal["fx"]), float(cal["fy"]), float(cal["cx"]), float(cal["cy"]), int(cal["width"]),
                      int(cal["height"]))


def oracle_predictor(path: str | Path) -> OraclePredictor:
    """The frontend's oracle predictor for a sequence (intrinsics from its ``calibration.yaml``)."""
    return OraclePredictor(sequence_intrinsics(path))
