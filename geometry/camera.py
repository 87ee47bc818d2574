"""Pinhole cameras: intrinsics, and the adjustments that image resizing and cropping make to them.

Convention: OpenCV camera frame (x right, y down, z forward); pixel ``(u, v)`` = (column, row) with integer pixel
centres, so the principal point of a centred ``W x H`` image is ``((W - 1) / 2, (H - 1) / 2)`` only if the
calibration says so: we never add or subtract 0.5 implicitly.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported lazily so that Intrinsics stays cheap to import
    import torch  # lazy: geometry imports without torch (see the TYPE_CHECKING note above)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width x height`` pixels, with optional OpenCV distortion."""

    fx: float
    """Focal length along u, in pixels."""
    fy: float
    """Focal length along v, in pixels."""
    cx: float
    """Principal point u coordinate, in pixels."""
    cy: float
    """Principal point v coordinate, in pixels."""
    width: int
    """Image width in pixels the intrinsics refer to."""
    height: int
    """Image height in pixels the intrinsics refer to."""
    distortion: tuple[float, ...] = ()
    """OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]); empty means none."""

    def K(self) -> np.ndarray:
        """The ``[3, 3]`` float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    @classmethod
    def from_K(cls, K: np.ndarray, *, width: int, height: int, distortion: tuple[float, ...] = ()) -> Intrinsics:
        """Build from a ``[3, 3]`` camera matrix."""
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
                   tuple(float(d) for d in distortion))

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return any(d != 0.0 for d in self.distortion)

    def resized(self, *, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same image resized to ``width x height`` (each axis scaled independently)."""
        sx = width / self.width
        sy = height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
                       width=int(width), height=int(height))

    def cropped(self, *, left: float, top: float, width: int, height: int) -> Intrinsics:
        """Intrinsics after cropping a ``width x height`` window whose top-left corner is ``(left, top)``."""
        return replace(self, cx=self.cx - left, cy=self.cy - top, width=int(width), height=int(height))


# ----- pure projection functions (torch) -----------------------------------------------------------------------------
# These ignore ``distortion`` (they model the ideal pinhole); undistort images first when it matters.

def image_pixel_grid(*, width: int, height: int, dtype: torch.dtype | None = None,
                     device: torch.device | str | None = None) -> torch.Tensor:
    """Pixel coordinates ``[H, W, 2]`` = ``(u, v)`` (column, row) at integer pixel centres, as a torch tensor.

    The one pixel grid of the project (``geometry.rays.pixel_grid`` is its flat form); keyword-only, so that width
    and height cannot be swapped."""
    import torch  # lazy: geometry imports without torch (see the TYPE_CHECKING note above)

    if height <= 0 or width <= 0:
        raise ValueError(f"pixel grid: image size must be positive, got {width}x{height}")
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype or torch.float32, device=device),
                          torch.arange(width, dtype=dtype or torch.float32, device=device), indexing="ij")
    return torch.stack([u, v], dim=-1)


def camera_rays(intrinsics: Intrinsics, *, dtype: torch.dtype | None = None,
                device: torch.device | str | None = None) -> torch.Tensor:
    """Per-pixel ray directions ``[H, W, 3]`` in the camera frame with ``z = 1``: ``((u - cx)/fx, (v - cy)/fy, 1)``."""
    import torch  # lazy: geometry imports without torch (see the TYPE_CHECKING note above)

    g = image_pixel_grid(width=intrinsics.width, height=intrinsics.height, dtype=dtype, device=device)
    x = (g[..., 0] - intrinsics.cx) / intrinsics.fx
    y = (g[..., 1] - intrinsics.cy) / intrinsics.fy
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def depth_to_points(depth: torch.Tensor, intrinsics: Intrinsics) -> torch.Tensor:
    """Back-project a depth map ``[..., H, W]`` (metres along z, 0 = invalid) to camera-frame points ``[..., H, W, 3]``.

    Invalid pixels give the point ``(0, 0, 0)``. ``depth``'s last two dimensions must match the intrinsics' size.
    """
    if tuple(depth.shape[-2:]) != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth is {tuple(depth.shape[-2:])} but the intrinsics are for "
                         f"{intrinsics.height}x{intrinsics.width}")
    return depth[..., None] * camera_rays(intrinsics, dtype=depth.dtype, device=depth.device)


def points_to_pixels(points: torch.Tensor, intrinsics: Intrinsics, *,
                     min_depth: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project camera-frame points ``[..., 3]`` to pixels: returns ``(uv [..., 2], z [...], valid [...])``.

    ``uv`` uses integer pixel centres; ``valid`` is ``z > min_depth`` and ``uv`` inside ``[-0.5, W - 0.5) x
    [-0.5, H - 0.5)`` (the area of the image's pixels). Points behind the camera get ``uv = 0``.
    """
    import torch  # lazy: geometry imports without torch (see the TYPE_CHECKING note above)

    z = points[..., 2]
    front = z > min_depth
    zs = torch.where(front, z, torch.ones_like(z))
    u = intrinsics.fx * points[..., 0] / zs + intrinsics.cx
    v = intrinsics.fy * points[..., 1] / zs + intrinsics.cy
    u = torch.where(front, u, torch.zeros_like(u))
    v = torch.where(front, v, torch.zeros_like(v))
    inside = (u >= -0.5) & (u < intrinsics.width - 0.5) & (v >= -0.5) & (v < intrinsics.height - 0.5)
    return torch.stack([u, v], dim=-1), z, front & inside
