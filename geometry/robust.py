"""Robust (M-estimator) weights for iteratively reweighted least squares, shared by tracking and the backend."""

from __future__ import annotations

import torch

__all__ = ["huber_weight"]


def huber_weight(x: torch.Tensor, k: float) -> torch.Tensor:
    """IRLS Huber weights, same shape as ``x`` (the whitened residuals): 1 where ``|x| < k``, else ``k/|x|``.

    ``k/k == 1`` exactly, and NaN stays NaN (as ``k/|x|`` would)."""
    return torch.div(k, x.abs().clamp_min_(k))
