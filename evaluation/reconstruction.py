"""Reconstruction metrics: Accuracy, Completion and Chamfer distance between point clouds (paper §4.2).

Protocol (both clouds in the same world frame and units, metres):

* Accuracy = mean over estimated points of the distance to the nearest ground-truth point;
* Completion = mean over ground-truth points of the distance to the nearest estimated point;
* Chamfer = (Accuracy + Completion) / 2;
* distances above ``threshold`` (0.5 m) are outliers and are discarded from each mean (the fraction kept is
  reported as ``accuracy_inliers`` / ``completion_inliers``); when every distance is an outlier the mean is
  ``threshold`` (the cap).

Nearest neighbours come from SciPy's ``cKDTree``. No alignment is done here: align the estimate first (for example
with the trajectory's Sim(3)) if it lives in another frame.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class ReconstructionMetrics:
    """Cloud-to-cloud metrics; distances in the clouds' units."""

    accuracy: float
    """Mean distance estimate -> nearest ground truth, outliers discarded."""
    completion: float
    """Mean distance ground truth -> nearest estimate, outliers discarded."""
    chamfer: float
    """(accuracy + completion) / 2."""
    accuracy_inliers: float
    """Fraction of estimated points within ``threshold`` of the ground truth."""
    completion_inliers: float
    """Fraction of ground-truth points within ``threshold`` of the estimate."""
    threshold: float
    """Outlier threshold used."""
    n_est: int
    """Number of estimated points."""
    n_gt: int
    """Number of ground-truth points."""

    def summary(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)


def nearest_distances(query: np.ndarray, reference: np.ndarray, *, workers: int = 1,
                      max_distance: float | None = None) -> np.ndarray:
    """Distance from each ``query [N, 3]`` point to its nearest ``reference [M, 3]`` point, ``[N]``.

    ``max_distance``: only neighbours this close are searched for (``inf`` where there is none). The metrics
    discard distances above their threshold anyway, and the bound keeps the search fast for points far outside
    the reference cloud (for such a point an unbounded k-d tree search visits almost every node: a 1.4 M-point map
    with a third of its points metres away took minutes instead of seconds).
    """
    tree = cKDTree(np.asarray(reference, dtype=np.float64))
    bound = np.inf if max_distance is None else float(np.nextafter(max_distance, np.inf))  # keep d == max_distance
    d, _ = tree.query(np.asarray(query, dtype=np.float64), k=1, workers=workers, distance_upper_bound=bound)
    return d


def _clean(points: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} cloud must be [N, 3], got {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        raise ValueError(f"{name} cloud has no finite points")
    return p


def _inlier_mean(d: np.ndarray, threshold: float) -> tuple[float, float]:
    keep = d <= threshold
    frac = float(keep.mean())
    return (float(d[keep].mean()) if keep.any() else float(threshold)), frac


def reconstruction_metrics(est: np.ndarray, gt: np.ndarray, *, threshold: float = 0.5,
                           workers: int = 1) -> ReconstructionMetrics:
    """Accuracy / Completion / Chamfer of ``est [N, 3]`` against ``gt [M, 3]`` (see the module docstring).

    Non-finite points are dropped. Raises ``ValueError`` for empty clouds or a non-positive threshold.
    """
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    e = _clean(est, "estimated")
    g = _clean(gt, "ground-truth")
    acc, acc_in = _inlier_mean(nearest_distances(e, g, workers=workers, max_distance=threshold), threshold)
    comp, comp_in = _inlier_mean(nearest_distances(g, e, workers=workers, max_distance=threshold), threshold)
    return ReconstructionMetrics(accuracy=acc, completion=comp, chamfer=0.5 * (acc + comp), accuracy_inliers=acc_in,
                                 completion_inliers=comp_in, threshold=float(threshold), n_est=len(e), n_gt=len(g))


def score_run(*, run_dir: str | Path, sequence: str | Path, threshold: float = 0.5) -> dict:
    """See :func:`evaluation.run_score.score_run` (kept here for the benchmark runner's import)."""
    from evaluation.run_score import score_run as _score_run  # lazy: import cycle (run_score imports this module)

    return _score_run(run_dir=run_dir, sequence=sequence, threshold=threshold)
