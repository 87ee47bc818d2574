"""Score a finished run's map against a sequence's ground truth (used by the benchmark runner).

* Estimate: ``<run_dir>/map.ply`` in the run's world frame; the run's ``trajectory.txt`` gives the Sim(3) that
  aligns that frame to the ground truth (Umeyama on the associated camera centres, as for the ATE), and the map is
  moved with it before the cloud metrics.
* Ground-truth cloud: ``<sequence>/gt.ply`` when present (``online3r-synth`` writes one), else built from the
  sequence's depth maps and ground-truth poses (every ``frame_step``-th frame, every ``pixel_step``-th pixel,
  voxel-filtered at 2 cm). Ground-truth trajectory: the sequence reader's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluation.ply import read_ply
from evaluation.reconstruction import reconstruction_metrics
from evaluation.trajectory import evaluate_arrays
from evaluation.tum_io import read_tum
from frontend.sources import open_source


def _voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    _, idx = np.unique((keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2], return_index=True)
    return points[np.sort(idx)]


def ground_truth_cloud(sequence: str | Path, *, frame_step: int = 5, pixel_step: int = 4,
                       voxel: float = 0.02) -> np.ndarray:
    """World-frame ground-truth points ``[N, 3]`` of a sequence (see the module docstring); raises ``ValueError``."""
    seq = Path(sequence)
    if (seq / "gt.ply").is_file():
        return read_ply(seq / "gt.ply")[0]

    chunks = []
    for rec in open_source(seq, stride=frame_step):
        if rec.depth is None or rec.T_world_cam is None or rec.intrinsics is None:
            continue
        k = rec.intrinsics
        d = rec.depth[::pixel_step, ::pixel_step].astype(np.float64)
        v, u = np.mgrid[0:rec.height:pixel_step, 0:rec.width:pixel_step]
        ok = d > 0
        p = np.stack([(u[ok] - k.cx) / k.fx * d[ok], (v[ok] - k.cy) / k.fy * d[ok], d[ok]], 1)
        chunks.append(p @ rec.T_world_cam[:3, :3].T + rec.T_world_cam[:3, 3])
    if not chunks:
        raise ValueError(f"{seq} has no ground-truth cloud: no gt.ply and no frames with depth, pose and intrinsics")
    return _voxel(np.concatenate(chunks), voxel)


def score_run(*, run_dir: str | Path, sequence: str | Path, threshold: float = 0.5) -> dict:
    """Accuracy / Completion / Chamfer of ``run_dir/map.ply`` against ``sequence``, after Sim(3) alignment.

    Returns the :class:`~evaluation.reconstruction.ReconstructionMetrics` fields plus ``alignment_scale`` and the
    ``ate_rmse`` of the alignment. Raises ``ValueError`` / ``OSError`` when a file is missing or unusable.
    """
    run = Path(run_dir)
    est, _ = read_ply(run / "map.ply")

    gt = open_source(sequence).ground_truth()
    if gt is None:
        raise ValueError(f"{sequence} has no ground-truth trajectory to align the map with")
    ets, eposes = read_tum(run / "trajectory.txt", what="estimated")
    res = evaluate_arrays(gt[0], gt[1], ets, eposes, align="sim3")
    aligned = res.scale * est @ res.rotation.T + res.translation
    out = reconstruction_metrics(aligned, ground_truth_cloud(sequence), threshold=threshold).summary()
    out.update(alignment_scale=res.scale, ate_rmse=res.ate_rmse)
    return out
