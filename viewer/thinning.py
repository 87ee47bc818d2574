"""Choosing which points of a keyframe cloud to draw: validity, confidence percentile, voxel grid and a count cap.

All functions are pure and work on flat arrays: points ``[N, 3]`` in the keyframe's camera frame, confidences
``[N]``. The draw order of a keyframe is a fixed random permutation of its points, so the points kept under a
smaller cap are a subset of those kept under a larger one (lowering the cap never makes points jump around).
"""

from __future__ import annotations

import numpy as np

from viewer.errors import ViewerError


def valid_mask(points: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """Bool ``[N]``: finite point, finite positive confidence, and not the all-zero "no point" marker."""
    p = np.asarray(points)
    c = np.asarray(conf)
    if p.ndim != 2 or p.shape[1] != 3 or c.shape != (p.shape[0],):
        raise ViewerError(f"expected points [N, 3] and confidences [N], got {p.shape} and {c.shape}")
    return np.isfinite(p).all(axis=1) & np.isfinite(c) & (c > 0) & np.any(p != 0, axis=1)


def confidence_threshold(conf: np.ndarray, percentile: float) -> float:
    """The confidence below which the lowest ``percentile`` percent of ``conf`` lies (``-inf`` for 0 or empty)."""
    if not 0.0 <= percentile <= 100.0:
        raise ViewerError(f"confidence percentile must be in [0, 100], got {percentile}")
    c = np.asarray(conf, dtype=np.float64).reshape(-1)
    if percentile == 0.0 or c.size == 0:
        return float("-inf")
    return float(np.percentile(c, percentile))


def voxel_first(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the first point (in the given order) falling in each cubic voxel of edge ``voxel``.

    The result is sorted ascending, i.e. it keeps the original order. ``voxel <= 0`` keeps every point.
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if voxel <= 0 or n == 0:
        return np.arange(n)
    keys = np.floor(p / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def draw_order(n: int, *, seed: int) -> np.ndarray:
    """A reproducible random permutation of ``range(n)`` (the order in which points are kept)."""
    return np.random.default_rng(seed).permutation(n)


def select(points: np.ndarray, conf: np.ndarray, *, order: np.ndarray, percentile: float, voxel: float,
           cap: int) -> np.ndarray:
    """Indices into ``points`` to draw: valid, at or above the confidence percentile, one per voxel, at most ``cap``.

    ``order`` is the keyframe's draw order (a permutation of ``range(N)``); earlier points win voxels and survive
    the cap. ``voxel`` is in the units of ``points``. Returns int64 indices in draw order.
    """
    valid = valid_mask(points, conf)
    if order.shape != (len(valid),):
        raise ViewerError(f"draw order has shape {order.shape}, expected ({len(valid)},)")
    thr = confidence_threshold(np.asarray(conf)[valid], percentile)
    keep = valid & (np.asarray(conf) >= thr)
    idx = order[keep[order]]
    if voxel > 0:
        idx = idx[voxel_first(np.asarray(points)[idx], voxel)]
    return idx[: max(int(cap), 0)]


def per_keyframe_quota(*, max_points: int, n_keyframes: int) -> int:
    """Points each keyframe may show so that ``n_keyframes`` of them stay within ``max_points``.

    The quota is ``max_points`` halved until it fits (a power-of-two fraction), so it changes only about
    ``log2(n_keyframes)`` times as a map grows and clouds are re-sent that rarely; the total stays within
    ``[max_points / 2, max_points]`` once clouds are full.
    """
    if max_points < 1:
        raise ViewerError(f"max_points must be >= 1, got {max_points}")
    quota = max_points
    while n_keyframes > 0 and quota * n_keyframes > max_points and quota > 1:
        quota //= 2
    return quota
