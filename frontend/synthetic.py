"""Analytic two-view pointmaps with exact ground truth, for the frontend's tests and benchmark.

The scene is a smooth height field ``z_w = base + amp·sin(kx·x)·cos(ky·y)`` seen by pinhole cameras that look
roughly along world +z. Depth is found per pixel by fixed-point ray casting, so every quantity is exact up to
float round-off. (Full procedural scenes with images live in ``synth/``; this module only makes pointmaps.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from geometry import sim3
from geometry.camera import Intrinsics
from geometry.rays import backproject_depth, pixel_rays

__all__ = ["HeightField", "camera_points", "default_intrinsics", "fourier_descriptors", "render_depth"]


@dataclass(frozen=True)
class HeightField:
    """World surface ``z = base + amp·sin(kx·x)·cos(ky·y)`` (metres)."""

    base: float = 2.0
    """Mean height (distance in front of a camera at the origin), metres."""
    amp: float = 0.25
    """Amplitude of the undulation, metres."""
    kx: float = 2.0
    """Spatial frequency along world x, rad/m."""
    ky: float = 1.5
    """Spatial frequency along world y, rad/m."""

    def z(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Surface height at world ``(x, y)``."""
        return self.base + self.amp * torch.sin(self.kx * x) * torch.cos(self.ky * y)


def default_intrinsics(width: int, height: int) -> Intrinsics:
    """A pinhole camera with a ~65 degree horizontal field of view and a centred principal point."""
    f = 0.5 * width / math.tan(math.radians(65.0) / 2)
    return Intrinsics(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)


def render_depth(K: Intrinsics, T_world_cam: torch.Tensor, *, surface: HeightField | None = None,
                 iters: int = 40) -> torch.Tensor:
    """Depth ``[H, W]`` (metres along the camera z axis) of the height field seen from ``T_world_cam [8]``.

    Solves ``c_z + t·d_z = z(c_x + t·d_x, c_y + t·d_y)`` for the ray parameter ``t`` by damped fixed-point iteration
    (converges for the gentle slopes of the default surface). Computed in float64.
    """
    surf = surface or HeightField()
    T = T_world_cam.to(torch.float64)
    rays_c = pixel_rays(K, dtype=torch.float64)  # z = 1 rays: t is the depth
    R = sim3.quat_to_rotmat(T[3:7])
    d = rays_c @ R.T
    c = T[:3]
    t = torch.full((rays_c.shape[0],), surf.base - float(c[2]), dtype=torch.float64)
    for _ in range(iters):
        p = c + t[:, None] * d
        t_new = (surf.z(p[:, 0], p[:, 1]) - c[2]) / d[:, 2]
        t = 0.5 * t + 0.5 * t_new
    return t.reshape(K.height, K.width)


def fourier_descriptors(X: torch.Tensor, *, dim: int = 24, wavelength: float = 0.3, seed: int = 0) -> torch.Tensor:
    """Smooth unit descriptors ``[..., dim]`` of 3-D points ``[..., 3]``: random Fourier features of the position.

    ``<D(a), D(b)>`` is 1 at ``a = b`` and falls off over about ``wavelength`` metres, like a learnt descriptor that
    varies smoothly over a surface. ``dim`` must be even.

    The phases are computed in float64 and reduced to ``[0, 2π)`` there, the cosines and sines in float32 (errors
    ~1e-7, the precision the descriptors are used in; float64 trigonometry made these 60 % of the oracle's time at
    512x384).
    """
    if dim % 2:
        raise ValueError(f"fourier_descriptors: dim must be even, got {dim}")
    g = torch.Generator().manual_seed(seed)
    Bm = torch.randn(3, dim // 2, generator=g, dtype=torch.float64) * (2 * math.pi / wavelength) / math.sqrt(3)
    phase = torch.remainder(X.to(torch.float64) @ Bm.to(X.device), 2 * math.pi).float()
    feat = torch.cat([torch.cos(phase), torch.sin(phase)], dim=-1).mul_(1.0 / math.sqrt(dim // 2))
    return feat.to(X.dtype if X.dtype.is_floating_point else torch.float32)


def camera_points(K: Intrinsics, T_world_cam: torch.Tensor, *, surface: HeightField | None = None) -> torch.Tensor:
    """Camera-frame points ``[H*W, 3]`` (float64) of the height field seen from ``T_world_cam``."""
    return backproject_depth(render_depth(K, T_world_cam, surface=surface), K)


