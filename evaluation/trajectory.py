"""Trajectory metrics (ATE, RPE) computed with evo, as ``evo_ape tum GT EST -as`` does.

Protocol: estimated poses are associated with ground-truth poses by nearest timestamp (``max_diff``, default
0.01 in the files' units, evo's default); the estimate is aligned to the ground truth by Umeyama — Sim(3)
(rotation, translation and scale; the default, for monocular systems), SE(3), or not at all; then

* ATE = RMSE (and mean / median / max) of the translation error of the aligned positions (metres of the ground
  truth);
* RPE between consecutive associated poses (``delta = 1`` pose), on the aligned trajectory: translation RMSE
  (ground-truth units) and rotation-angle RMSE (degrees).

All poses are ``T_world_cam``. The trajectory maths itself is evo's; this module only arranges inputs and outputs.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D

from evaluation.tum_io import poses_to_matrices, read_tum

ALIGNMENTS = ("sim3", "se3", "none")
"""Accepted values of ``align``."""


class TrajectoryEvalError(ValueError):
    """The trajectories cannot be compared (too few matching timestamps, bad option); the message says why."""


@dataclass
class TrajectoryMetrics:
    """ATE and RPE of an estimated trajectory against ground truth."""

    ate_rmse: float
    """Root-mean-square translation error after alignment (ground-truth units, metres)."""
    ate_mean: float
    """Mean translation error after alignment."""
    ate_median: float
    """Median translation error after alignment."""
    ate_max: float
    """Largest translation error after alignment."""
    rpe_trans_rmse: float
    """RMSE of the relative-translation error between consecutive associated poses (aligned)."""
    rpe_rot_rmse_deg: float
    """RMSE of the relative-rotation angle error between consecutive associated poses, degrees."""
    scale: float
    """Scale of the alignment (1 for se3 / none): ground-truth units per estimate unit."""
    align: str
    """Alignment used: sim3, se3 or none."""
    n_matched: int
    """Number of associated pose pairs."""
    n_est: int
    """Number of poses in the estimate."""
    n_gt: int
    """Number of poses in the ground truth."""
    timestamps: np.ndarray = field(repr=False)
    """Timestamps of the associated poses ``[M]`` (the estimate's)."""
    errors: np.ndarray = field(repr=False)
    """Translation error of each associated pose ``[M]``."""
    gt_xyz: np.ndarray = field(repr=False)
    """Ground-truth camera centres of the associated poses ``[M, 3]``."""
    est_xyz: np.ndarray = field(repr=False)
    """Aligned estimated camera centres ``[M, 3]``."""
    rotation: np.ndarray = field(repr=False)
    """Alignment rotation ``[3, 3]`` (est -> gt frame)."""
    translation: np.ndarray = field(repr=False)
    """Alignment translation ``[3]``."""

    def summary(self) -> dict:
        """The scalar fields as a JSON-ready dict (keys ``ate_rmse``, ``rpe_*``, ``scale``, ...)."""
        return {k: v for k, v in asdict(self).items() if not isinstance(v, np.ndarray)}


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to each ``M [..., 3, 3]`` with positive determinant: ``U·diag(1, 1, d)·Vᵀ``
    from the SVD ``M = U·S·Vᵀ``, ``d = det(U·Vᵀ)``. Removes a uniform scale and small non-orthonormality."""
    M = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(M.shape[:-1])
    D[..., -1] = d
    return (U * D[..., None, :]) @ Vt


def make_trajectory(timestamps: np.ndarray, poses: np.ndarray) -> PoseTrajectory3D:
    """An evo trajectory from timestamps ``[N]`` and poses ``[N, 4, 4]`` or ``[N, 7]`` (t, q_xyzw), ``T_world_cam``."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 2 and poses.shape[1] == 7:
        poses = poses_to_matrices(poses)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(timestamps):
        raise TrajectoryEvalError(f"need {len(timestamps)} poses as [N, 4, 4] or [N, 7], got {poses.shape}")
    T = poses.copy()
    R = T[:, :3, :3]
    if np.any(np.linalg.det(R) <= 0):
        raise TrajectoryEvalError("a pose has a non-positive determinant")
    # accept similarity matrices (the scale is dropped, as MASt3R-SLAM's output does) and rotations that are not
    # exactly orthonormal (7-Scenes ground truth): evo refuses anything that is not in SO(3) to 1e-6
    T[:, :3, :3] = nearest_rotation(R)
    return PoseTrajectory3D(poses_se3=list(T), timestamps=np.asarray(timestamps, dtype=np.float64))


def evaluate_trajectory(gt: PoseTrajectory3D, est: PoseTrajectory3D, *, align: str = "sim3",
                        max_diff: float = 0.01, min_matches: int = 3) -> TrajectoryMetrics:
    """ATE/RPE of ``est`` against ``gt`` (see the module docstring). Inputs are not modified."""
    if align not in ALIGNMENTS:
        raise TrajectoryEvalError(f"align must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    n_gt, n_est = gt.num_poses, est.num_poses
    try:
        ref, e = sync.associate_trajectories(copy.deepcopy(gt), copy.deepcopy(est), max_diff=max_diff)
    except Exception as exc:  # evo raises its own SyncException
        raise TrajectoryEvalError(f"no estimated pose matches a ground-truth timestamp within {max_diff} "
                                  f"({exc}); are both files in the same time units?") from None
    if ref.num_poses < min_matches:
        raise TrajectoryEvalError(f"only {ref.num_poses} estimated pose(s) match a ground-truth timestamp within "
                                  f"{max_diff}; need {min_matches}")
    rot, trans, scale = np.eye(3), np.zeros(3), 1.0
    if align != "none":
        try:
            rot, trans, scale = e.align(ref, correct_scale=(align == "sim3"))
        except Exception as exc:  # degenerate geometry
            raise TrajectoryEvalError(f"cannot align the trajectories ({exc}); the matched camera centres may be "
                                      "collinear or identical") from None
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    st = ape.get_all_statistics()
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames,
                        all_pairs=False)
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames,
                        all_pairs=False)
    rpe_t.process_data((ref, e))
    rpe_r.process_data((ref, e))
    return TrajectoryMetrics(
        ate_rmse=float(st["rmse"]), ate_mean=float(st["mean"]), ate_median=float(st["median"]),
        ate_max=float(st["max"]), rpe_trans_rmse=float(rpe_t.get_statistic(metrics.StatisticsType.rmse)),
        rpe_rot_rmse_deg=float(rpe_r.get_statistic(metrics.StatisticsType.rmse)), scale=float(scale), align=align,
        n_matched=int(ref.num_poses), n_est=int(n_est), n_gt=int(n_gt), timestamps=np.asarray(e.timestamps),
        errors=np.asarray(ape.error), gt_xyz=np.asarray(ref.positions_xyz), est_xyz=np.asarray(e.positions_xyz),
        rotation=np.asarray(rot), translation=np.asarray(trans))


def evaluate_arrays(gt_timestamps: np.ndarray, gt_poses: np.ndarray, est_timestamps: np.ndarray,
                    est_poses: np.ndarray, *, align: str = "sim3", max_diff: float = 0.01) -> TrajectoryMetrics:
    """:func:`evaluate_trajectory` on arrays (poses ``[N, 4, 4]`` or ``[N, 7]``, ``T_world_cam``)."""
    return evaluate_trajectory(make_trajectory(gt_timestamps, gt_poses), make_trajectory(est_timestamps, est_poses),
                               align=align, max_diff=max_diff)


def evaluate_files(gt_path: str | Path, est_path: str | Path, *, align: str = "sim3",
                   max_diff: float = 0.01) -> TrajectoryMetrics:
    """:func:`evaluate_trajectory` on two TUM files (raises :class:`~evaluation.tum_io.TrajectoryFileError`)."""
    gts, gp = read_tum(gt_path, what="ground-truth")
    ets, ep = read_tum(est_path, what="estimated")
    return evaluate_arrays(gts, gp, ets, ep, align=align, max_diff=max_diff)
