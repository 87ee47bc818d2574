"""End-of-run trajectory score: ATE RMSE after Sim(3) Umeyama alignment, and the ground-truth path length.

A small private helper of the app (timestamp association + Umeyama, as ``evo_ape tum gt est -as``) so that every
run with ground truth prints its ATE; the evaluation package's ``online3r-eval`` is the reference scorer used by
``online3r-bench``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AteResult:
    """ATE of an estimated trajectory against ground truth."""

    ate_rmse: float
    """RMSE of the translation error after Sim(3) alignment, in ground-truth units (m)."""
    trajectory_length: float
    """Length of the ground-truth path over the associated poses, in m."""
    n_matched: int
    """Number of associated pose pairs."""
    scale: float
    """Scale of the alignment (estimate -> ground truth)."""


def associate(t_est: np.ndarray, t_gt: np.ndarray, *, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i_est, i_gt)`` matching each estimate to its nearest ground-truth time within ``max_diff``."""
    t_est, t_gt = np.asarray(t_est, np.float64), np.asarray(t_gt, np.float64)
    if len(t_gt) == 0 or len(t_est) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(t_gt)
    sorted_gt = t_gt[order]
    pos = np.clip(np.searchsorted(sorted_gt, t_est), 1, len(sorted_gt) - 1) if len(sorted_gt) > 1 else \
        np.zeros(len(t_est), np.int64)
    left = np.maximum(pos - 1, 0)
    choose = np.where(np.abs(sorted_gt[left] - t_est) <= np.abs(sorted_gt[pos] - t_est), left, pos)
    ok = np.abs(sorted_gt[choose] - t_est) <= max_diff
    return np.nonzero(ok)[0], order[choose[ok]]


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R [3,3], t [3], s)`` minimising ``sum ||dst - (s R src + t)||^2`` for ``[N, 3]`` point sets (N >= 3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var) if var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def ate(t_est: np.ndarray, p_est: np.ndarray, t_gt: np.ndarray, p_gt: np.ndarray, *,
        max_diff: float = 0.01) -> AteResult | None:
    """ATE of estimated camera centres ``p_est [N, 3]`` against ``p_gt [M, 3]`` (None with < 3 matches)."""
    ie, ig = associate(t_est, t_gt, max_diff=max_diff)
    if len(ie) < 3:
        return None
    src, dst = np.asarray(p_est, np.float64)[ie], np.asarray(p_gt, np.float64)[ig]
    R, t, s = umeyama_sim3(src, dst)
    err = dst - (s * src @ R.T + t)
    gt_sorted = dst[np.argsort(np.asarray(t_gt)[ig])]
    length = float(np.linalg.norm(np.diff(gt_sorted, axis=0), axis=1).sum())
    return AteResult(float(np.sqrt((err**2).sum(1).mean())), length, int(len(ie)), s)
