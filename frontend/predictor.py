"""The predictor interface the frontend calls, and the diagnostic oracle predictor.

A predictor turns one or two frames into pointmaps, like MASt3R's two-view decode (mast3r_slam.md §4):

* ``mono(view)``: the view's own points in its own camera frame (MASt3R decodes the image against itself);
* ``pair(view1, view2)``: ``(p1, p2)`` with ``p1`` view 1's points in view 1's frame and ``p2`` view 2's points
  **in view 1's frame** (one asymmetric decode).

Each :class:`Prediction` carries flattened ``X [H*W, 3]``, point confidence ``C [H*W]`` (>= 1), unit descriptors
``D [H*W, F]`` (or None: no descriptor refinement) and descriptor confidence ``Q [H*W]`` (>= 0).

The network implements the protocol in :mod:`frontend.network`. :class:`OraclePredictor` builds the same outputs
from sensor depth and ground-truth poses with configurable noise, scale error and dropout, to separate SLAM errors
from network errors (``--predictor oracle``).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

from frontend.errors import FrontendError
from frontend.synthetic import fourier_descriptors
from geometry import sim3
from geometry.camera import Intrinsics
from geometry.rays import backproject_depth

__all__ = ["OracleConfig", "OraclePredictor", "Prediction", "Predictor", "ViewLike"]


@dataclass
class Prediction:
    """One view's prediction, flattened (``n = u + W·v``)."""

    X: torch.Tensor
    """``float32 [H*W, 3]`` points in the frame the call states."""
    C: torch.Tensor
    """``float32 [H*W]`` point confidence (>= 1)."""
    D: torch.Tensor | None
    """``float32 [H*W, F]`` unit descriptors, or None."""
    Q: torch.Tensor
    """``float32 [H*W]`` descriptor confidence (>= 0)."""


@runtime_checkable
class ViewLike(Protocol):
    """What a predictor reads from a frame or keyframe (see :class:`frontend.keyframes.Frame`)."""

    frame_id: int
    img: torch.Tensor | None
    depth: torch.Tensor | None
    T_WC_gt: torch.Tensor | None

    @property
    def shape(self) -> tuple[int, int]: ...


@runtime_checkable
class Predictor(Protocol):
    """Two-view pointmap prediction (implemented by the network adapter and the oracle)."""

    def mono(self, view: ViewLike) -> Prediction:
        """The view's own points in its own camera frame."""
        ...

    def pair(self, view1: ViewLike, view2: ViewLike) -> tuple[Prediction, Prediction]:
        """``(view 1 in view 1's frame, view 2 in view 1's frame)``."""
        ...


@dataclass
class OracleConfig:
    """Noise model of the oracle predictor. All noise is reproducible: seeded by ``seed`` and the frame ids."""

    depth_noise: float = 0.01
    """Relative per-pixel depth noise (standard deviation as a fraction of depth; Kinect-like ~1%)."""
    point_noise: float = 0.0
    """Additional isotropic per-point noise, metres (standard deviation)."""
    scale_error: float = 0.0
    """Std of the log-scale error of each prediction (both views of a pair share it, as MASt3R's do)."""
    rot_noise_deg: float = 0.0
    """Std (degrees, per axis) of the error on the relative pose that places view 2 into view 1's frame."""
    trans_noise: float = 0.0
    """Std (metres, per axis) of the error on the relative translation of view 2."""
    dropout: float = 0.0
    """Fraction of pixels whose prediction is garbage (random depth, confidence 1, descriptor confidence 0)."""
    conf: float = 10.0
    """Point confidence C of good pixels (pixels without sensor depth get 1)."""
    desc_conf: float = 10.0
    """Descriptor confidence Q of good pixels (pixels without sensor depth or dropped get 0)."""
    desc_dim: int = 24
    """Descriptor size (even)."""
    desc_wavelength: float = 0.2
    """Spatial scale (metres) over which the oracle's descriptors decorrelate."""
    seed: int = 0
    """Seed of all the noise."""

    def __post_init__(self) -> None:
        for name in ("depth_noise", "point_noise", "scale_error", "rot_noise_deg", "trans_noise"):
            if getattr(self, name) < 0:
                raise FrontendError(f"oracle.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0:
            raise FrontendError(f"oracle.dropout must lie in [0, 1), got {self.dropout}")
        if self.conf < 1.0 or self.desc_conf < 0.0:
            raise FrontendError("oracle.conf must be >= 1 and oracle.desc_conf >= 0")
        if self.desc_dim < 2 or self.desc_dim % 2:
            raise FrontendError(f"oracle.desc_dim must be an even number >= 2, got {self.desc_dim}")


class OraclePredictor:
    """Pointmaps from sensor depth and ground-truth poses (a diagnostic stand-in for the network).

    Needs every view to carry ``depth [H, W]`` (metres, 0 = invalid) and ``T_WC_gt [8]`` at the working
    resolution, and the working-resolution intrinsics. Pixels without depth are filled with the view's median depth
    and get ``C = 1`` and ``Q = 0`` (MASt3R predicts every pixel, with low confidence where it is unsure).
    """

    _VIEW_CACHE = 4
    """Views whose noise-free quantities (filled depth, descriptors) are kept: a tracker pairs every frame with the
    same keyframe, so its half of each pair is computed once (at 512x384 a view's entry is 21 MB)."""

    def __init__(self, intrinsics: Intrinsics, *, config: OracleConfig | None = None) -> None:
        self.K = intrinsics
        self.config = config or OracleConfig()
        self._views: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def _gen(self, *ids: int) -> torch.Generator:
        key = ",".join(str(i) for i in (self.config.seed, *ids)).encode()
        return torch.Generator().manual_seed(zlib.crc32(key))

    def _inputs(self, view: ViewLike) -> tuple[torch.Tensor, torch.Tensor]:
        if view.depth is None or view.T_WC_gt is None:
            raise FrontendError(f"oracle predictor: frame {view.frame_id} has no depth or ground-truth pose; the "
                                "oracle needs a source with both (e.g. 7-Scenes, TUM RGB-D, synthetic)")
        depth = view.depth
        if tuple(depth.shape) != (self.K.height, self.K.width):
            raise FrontendError(f"oracle predictor: depth is {tuple(depth.shape)} (H, W) but the intrinsics are for "
                                f"{self.K.height}x{self.K.width}; resize depth with the image")
        return depth.float(), view.T_WC_gt.to(torch.float64)

    def _own_points(self, view: ViewLike, pair_key: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor,
                                                                              torch.Tensor, torch.Tensor]:
        """Noisy camera-frame points [HW, 3] (float64), C, Q and the view's descriptors D."""
        cfg = self.config
        depth, T = self._inputs(view)
        d, has, fill, desc = self._view(view, depth, T)
        g = self._gen(view.frame_id, *pair_key)
        noisy = d * (1.0 + cfg.depth_noise * torch.randn(d.shape, generator=g, dtype=torch.float64))
        if cfg.dropout > 0 or cfg.point_noise > 0:  # else the draws below change nothing (none come after them)
            drop = torch.rand(d.shape, generator=g, dtype=torch.float64) < cfg.dropout
            garbage = fill * torch.exp(0.5 * torch.randn(d.shape, generator=g, dtype=torch.float64))
            noisy = torch.where(drop, garbage, noisy)
            good = has & ~drop
        else:
            good = has
        X = backproject_depth(noisy.clamp_min(1e-3).reshape(depth.shape), self.K)
        if cfg.point_noise > 0:
            X = X + cfg.point_noise * torch.randn(X.shape, generator=g, dtype=torch.float64)
        C = torch.where(good, torch.full_like(d, cfg.conf), torch.ones_like(d)).float()
        Q = torch.where(good, torch.full_like(d, cfg.desc_conf), torch.zeros_like(d)).float()
        return X, C, Q, desc

    def _view(self, view: ViewLike, depth: torch.Tensor, T: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The view's noise-free part, cached: depth with holes filled by the median ``[HW]`` (float64), the hole
        mask, the fill value and the descriptors ``[HW, F]`` of its exact world points."""
        key = (view.frame_id, view.depth.data_ptr())  # type: ignore[union-attr]  # _inputs checked it
        hit = self._views.get(key)
        if hit is not None:
            return hit
        d = depth.reshape(-1).double()
        has = d > 0
        fill = d[has].median() if bool(has.any()) else torch.tensor(1.0, dtype=torch.float64)
        d = torch.where(has, d, fill)
        world = sim3.act(T, backproject_depth(d.reshape(depth.shape), self.K))
        desc = fourier_descriptors(world, dim=self.config.desc_dim, wavelength=self.config.desc_wavelength,
                                   seed=self.config.seed).float()
        if len(self._views) >= self._VIEW_CACHE:
            self._views.pop(next(iter(self._views)))
        self._views[key] = (d, has, fill, desc)
        return self._views[key]

    def _scale(self, *ids: int) -> float:
        if self.config.scale_error == 0:
            return 1.0
        g = self._gen(-1, *ids)
        return math.exp(self.config.scale_error * float(torch.randn(1, generator=g, dtype=torch.float64)))

    def mono(self, view: ViewLike) -> Prediction:
        """View's own points in its own frame (depth-based, noisy)."""
        X, C, Q, D = self._own_points(view, (-2,))
        s = self._scale(view.frame_id)
        return Prediction(X=(s * X).float(), C=C, D=D, Q=Q)

    def pair(self, view1: ViewLike, view2: ViewLike) -> tuple[Prediction, Prediction]:
        """``(view 1 in frame 1, view 2 in frame 1)`` using the true relative pose (plus the configured error)."""
        cfg = self.config
        key = (view1.frame_id, view2.frame_id)
        X1, C1, Q1, D1 = self._own_points(view1, key)
        X2, C2, Q2, D2 = self._own_points(view2, key)
        _, T1 = self._inputs(view1)
        _, T2 = self._inputs(view2)
        T12 = sim3.relative(T1, T2)
        if cfg.rot_noise_deg > 0 or cfg.trans_noise > 0:
            g = self._gen(-3, *key)
            xi = torch.zeros(7, dtype=torch.float64)
            xi[:3] = cfg.trans_noise * torch.randn(3, generator=g, dtype=torch.float64)
            xi[3:6] = math.radians(cfg.rot_noise_deg) * torch.randn(3, generator=g, dtype=torch.float64)
            T12 = sim3.retract(T12, xi)
        X21 = sim3.act(T12, X2)
        s = self._scale(*key)
        return (Prediction(X=(s * X1).float(), C=C1, D=D1, Q=Q1),
                Prediction(X=(s * X21).float(), C=C2, D=D2, Q=Q2))
