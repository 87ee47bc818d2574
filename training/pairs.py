"""Training-pair geometry: pair settings and camera (``geometry.camera.Intrinsics``), exact ground-truth
pointmaps and pixel correspondences.

For a pair (view 1, view 2) with relative pose ``T_c1_c2`` (maps camera-2 coordinates into camera 1):

- ``pts1 [H, W, 3]``: view 1's points in camera 1 (metres); ``pts2 [H, W, 3]``: view 2's points **in camera 1**
  (what MASt3R's head 2 predicts); ``pts2_own``: view 2's points in camera 2 (for the swapped pass).
- ``corr [H*W]``: for every view-2 pixel ``n = u + W*v``, the linear index of the view-1 pixel that sees the same
  surface point (nearest pixel centre), or ``-1`` when it is outside view 1 or occluded there.

The pairs themselves are frames of ``synth`` camera paths (:mod:`training.synth_pairs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from geometry.camera import Intrinsics, camera_rays


@dataclass(frozen=True)
class PairConfig:
    """Image size, camera and pixel noise of training pairs."""

    width: int = 128
    """Image width, pixels (a multiple of the patch size 16)."""
    height: int = 96
    """Image height, pixels (a multiple of 16)."""
    focal: float = 100.0
    """Focal length, pixels (100 px at 128 wide is a 65-degree horizontal field of view)."""
    noise: float = 0.01
    """Pixel noise standard deviation (intensity in [0, 1])."""
    min_overlap: float = 0.3
    """Reject pairs where fewer view-2 pixels than this fraction have a valid correspondence."""

    def __post_init__(self) -> None:
        if self.width % 16 or self.height % 16 or self.width <= 0 or self.height <= 0:
            raise ValueError(f"pair size {self.width}x{self.height} must be positive multiples of 16")
        if self.focal <= 0 or self.noise < 0 or not 0 <= self.min_overlap <= 1:
            raise ValueError("focal must be positive, noise >= 0 and min_overlap in [0, 1]")

    @classmethod
    def from_meta(cls, data: dict) -> PairConfig:
        """The config stored in a pool's ``meta.json`` (keys of older pool versions that no longer exist, such
        as the box-room motion ranges, are ignored)."""
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in data.items() if k in known})

    def camera(self) -> Intrinsics:
        """The pinhole camera of both views: square pixels, principal point at the image centre."""
        return Intrinsics(self.focal, self.focal, (self.width - 1) / 2, (self.height - 1) / 2, self.width,
                          self.height)


def correspondences(depth1: Tensor, pts2_in1: Tensor, cam: Intrinsics, *, rel_tol: float = 0.03) -> Tensor:
    """``[..., H*W]`` int64 view-1 pixel index of every view-2 pixel (``-1``: outside view 1 or occluded).

    Args:
        depth1: ``[..., H, W]`` camera-1 depth.
        pts2_in1: ``[..., H, W, 3]`` view-2 points in camera 1.
        cam: intrinsics of view 1.
        rel_tol: a projected point is visible in view 1 if its depth is within ``rel_tol`` (relative) of view 1's
            depth at the nearest pixel.
    """
    x, y, z = pts2_in1.unbind(-1)
    zs = z.clamp(min=1e-6)
    u = torch.round(cam.fx * x / zs + cam.cx)
    v = torch.round(cam.fy * y / zs + cam.cy)
    inside = (z > 1e-3) & (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
    idx = (v.clamp(0, cam.height - 1) * cam.width + u.clamp(0, cam.width - 1)).long()
    flat_d = depth1.flatten(-2)
    idx_f = idx.flatten(-2)
    d_at = flat_d.gather(-1, idx_f)
    visible = inside.flatten(-2) & ((d_at - z.flatten(-2)).abs() <= rel_tol * d_at)
    return torch.where(visible, idx_f, torch.full_like(idx_f, -1))


def pair_geometry(depth1: Tensor, depth2: Tensor, T_c1_c2: Tensor, cam: Intrinsics) -> dict[str, Tensor]:
    """Ground-truth pointmaps and correspondences of (batched) pairs.

    Args:
        depth1, depth2: ``[..., H, W]`` depths, metres.
        T_c1_c2: ``[..., 4, 4]`` camera 2 -> camera 1.
        cam: intrinsics of both views.

    Returns:
        ``pts1``, ``pts2`` (view 2 in camera 1), ``pts2_own`` (view 2 in camera 2), each ``[..., H, W, 3]``,
        and ``corr [..., H*W]`` (see :func:`correspondences`).
    """
    rays = camera_rays(cam, device=depth1.device).to(depth1)  # dtype of the depths
    pts1 = depth1[..., None] * rays
    pts2_own = depth2[..., None] * rays
    R = T_c1_c2[..., None, None, :3, :3]
    t = T_c1_c2[..., None, None, :3, 3]
    pts2 = (R @ pts2_own[..., None])[..., 0] + t
    return {"pts1": pts1, "pts2": pts2, "pts2_own": pts2_own,
            "corr": correspondences(depth1, pts2, cam)}
