"""Fusion of a new pointmap into a canonical one (mast3r_slam.md §3; the paper's Eq. 3 is the default mode).

State per map: ``X [H*W, 3]`` canonical points (in the map's own camera frame), ``C [H*W]`` **accumulated**
confidence, ``N`` number of fused maps (the average confidence ``C/N`` is what thresholds see), ``N_updates``
update calls, and ``score`` (``best_score`` mode only). All functions are pure: they return a new :class:`MapState`.

Modes:

* ``weighted_pointmap`` (default): ``X <- (C·X + C_new·X_new)/(C + C_new)``, ``C <- C + C_new``, ``N += 1``.
* ``weighted_spherical``: the same average on spherical coordinates ``(r, atan2(y, x), acos(z/r))`` (naive, no
  angle wrapping, as the original), converted back.
* ``first``: only the first update after initialisation replaces the map (N = 1); later ones are ignored.
* ``recent``: always replace (N = 1).
* ``best_score``: replace (N = 1) when the new map's confidence score (median or mean of ``C_new``) beats the stored.
* ``indep_conf``: per pixel, replace point and confidence where ``C_new > C`` (N = 1).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from frontend.config import FILTERING_MODES
from frontend.errors import FrontendError

__all__ = ["MapState", "fuse", "init_map", "to_spherical", "from_spherical"]


@dataclass
class MapState:
    """A canonical pointmap with its fusion bookkeeping."""

    X: torch.Tensor
    """``[H*W, 3]`` canonical points in the map's own camera frame."""
    C: torch.Tensor
    """``[H*W]`` accumulated confidence (``C/N`` is the average)."""
    N: int = 1
    """Number of maps averaged into ``X`` (0 = not initialised)."""
    N_updates: int = 1
    """Number of update calls, including the initialisation."""
    score: float = float("nan")
    """Confidence score of the stored map (``best_score`` mode)."""

    def average_conf(self) -> torch.Tensor:
        """``C / N`` (``[H*W]``); ``+inf`` where ``N == 0`` as in MASt3R-SLAM's relocalisation quirk."""
        return self.C / self.N if self.N > 0 else torch.full_like(self.C, float("inf"))


def _score(C: torch.Tensor, how: str) -> float:
    return float(C.median()) if how == "median" else float(C.mean())


def init_map(X: torch.Tensor, C: torch.Tensor, *, score: str = "median") -> MapState:
    """A map initialised from one prediction (``N = N_updates = 1``)."""
    _check(X, C)
    return MapState(X=X.clone(), C=C.clone(), N=1, N_updates=1, score=_score(C, score))


def _check(X: torch.Tensor, C: torch.Tensor) -> None:
    if X.dim() != 2 or X.shape[-1] != 3 or C.shape != X.shape[:1]:
        raise FrontendError(f"fusion: expected X [H*W, 3] and C [H*W], got {tuple(X.shape)} and {tuple(C.shape)}")


def to_spherical(X: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` points to ``(r, φ = atan2(y, x), θ = acos(z/r))`` (``θ = 0`` for the zero point)."""
    r = X.norm(dim=-1)
    phi = torch.atan2(X[..., 1], X[..., 0])
    cos_t = torch.where(r > 0, X[..., 2] / torch.where(r > 0, r, torch.ones_like(r)), torch.ones_like(r))
    theta = torch.acos(cos_t.clamp(-1.0, 1.0))
    return torch.stack([r, phi, theta], dim=-1)


def from_spherical(S: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_spherical`."""
    r, phi, theta = S.unbind(-1)
    st = torch.sin(theta)
    return torch.stack([r * st * torch.cos(phi), r * st * torch.sin(phi), r * torch.cos(theta)], dim=-1)


def fuse(state: MapState | None, X_new: torch.Tensor, C_new: torch.Tensor, *, mode: str = "weighted_pointmap",
         score: str = "median") -> MapState:
    """Fuse ``X_new [H*W, 3]`` (already in the map's frame) with confidence ``C_new [H*W]`` into ``state``.

    ``state is None`` or ``state.N == 0`` initialises the map from the new one (every mode).
    """
    _check(X_new, C_new)
    if mode not in FILTERING_MODES:
        raise FrontendError(f"fusion: mode must be one of {', '.join(FILTERING_MODES)}, got {mode!r}")
    if state is None or state.N == 0:
        return init_map(X_new, C_new, score=score)
    if state.X.shape != X_new.shape:
        raise FrontendError(f"fusion: new map {tuple(X_new.shape)} does not match the stored {tuple(state.X.shape)}")
    n_up = state.N_updates + 1
    X_new = X_new.to(state.X.dtype)
    C_new = C_new.to(state.C.dtype)
    if mode == "weighted_pointmap":
        Cs = state.C + C_new
        X = (state.C[:, None] * state.X + C_new[:, None] * X_new) / Cs[:, None]
        return MapState(X=X, C=Cs, N=state.N + 1, N_updates=n_up, score=state.score)
    if mode == "weighted_spherical":
        Cs = state.C + C_new
        S = (state.C[:, None] * to_spherical(state.X) + C_new[:, None] * to_spherical(X_new)) / Cs[:, None]
        return MapState(X=from_spherical(S), C=Cs, N=state.N + 1, N_updates=n_up, score=state.score)
    if mode == "first":
        if state.N_updates == 1:
            return MapState(X=X_new.clone(), C=C_new.clone(), N=1, N_updates=n_up, score=state.score)
        return replace(state, N_updates=n_up)
    if mode == "recent":
        return MapState(X=X_new.clone(), C=C_new.clone(), N=1, N_updates=n_up, score=state.score)
    if mode == "best_score":
        s = _score(C_new, score)
        if not s <= state.score:  # also replaces a NaN stored score
            return MapState(X=X_new.clone(), C=C_new.clone(), N=1, N_updates=n_up, score=s)
        return replace(state, N_updates=n_up)
    # indep_conf
    better = C_new > state.C
    X = torch.where(better[:, None], X_new, state.X)
    C = torch.where(better, C_new, state.C)
    return MapState(X=X, C=C, N=1, N_updates=n_up, score=state.score)
