"""Timestamp association: pair each query timestamp with the nearest reference timestamp within a tolerance."""

from __future__ import annotations

import numpy as np


def associate_nearest(query: np.ndarray, reference: np.ndarray, *, max_diff: float) -> np.ndarray:
    """Index into ``reference`` of the nearest timestamp to each of ``query``, or ``-1`` when farther than
    ``max_diff`` (same units as the timestamps). ``reference`` need not be sorted. Returns ``int64 [len(query)]``.
    """
    query = np.asarray(query, dtype=np.float64).reshape(-1)
    reference = np.asarray(reference, dtype=np.float64).reshape(-1)
    out = np.full(len(query), -1, dtype=np.int64)
    if len(reference) == 0 or len(query) == 0:
        return out
    order = np.argsort(reference, kind="stable")
    ref = reference[order]
    hi = np.clip(np.searchsorted(ref, query), 0, len(ref) - 1)
    lo = np.clip(hi - 1, 0, len(ref) - 1)
    pick = np.where(np.abs(ref[lo] - query) <= np.abs(ref[hi] - query), lo, hi)
    ok = np.abs(ref[pick] - query) <= max_diff
    out[ok] = order[pick[ok]]
    return out
