"""Rays, pixel grids, depth backprojection and ray-constraining of pointmaps (torch, batched).

Conventions (DEVELOPERS.md, mast3r_slam.md §0/§2): OpenCV camera (x right, y down, z forward); pixel ``(u, v)`` =
(column, row) with integer pixel centres and no 0.5 offsets; flattened pixel index ``n = u + W·v``. Pointmaps are
``[..., H*W, 3]`` in the camera frame their name says, in metres (or MASt3R's metric-ish units).
"""

from __future__ import annotations

import torch

from geometry.camera import Intrinsics, camera_rays, depth_to_points, image_pixel_grid

__all__ = [
    "backproject_depth",
    "constrain_to_rays",
    "pixel_grid",
    "pixel_rays",
    "safe_normalize",
]


def pixel_grid(*, width: int, height: int, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """Pixel coordinates ``[H*W, 2]`` = ``(u, v)``, row-major (``n = u + W·v``): ``geometry.camera.image_pixel_grid``
    flattened (keyword-only, so that width and height cannot be swapped)."""
    return image_pixel_grid(width=width, height=height, dtype=dtype, device=device).reshape(-1, 2)


def safe_normalize(X: torch.Tensor, *, eps: float = 1e-12) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit rays and norms of points ``[..., 3]``: ``(X/|X|, |X|)``; zero points give ray 0, norm 0 (no NaN).

    Uses ``torch.where`` rather than masking by multiplication so that a zero point cannot produce ``0·NaN``.
    """
    n = X.norm(dim=-1, keepdim=True)
    ok = n > eps
    ray = torch.where(ok, X / torch.where(ok, n, torch.ones_like(n)), torch.zeros_like(X))
    return ray, n[..., 0]


def pixel_rays(K: Intrinsics, *, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """Rays ``[H*W, 3]`` = ``((u - cx)/fx, (v - cy)/fy, 1)`` for every pixel of ``K``'s image (z = 1, not unit)."""
    if not isinstance(K, Intrinsics):
        raise TypeError(f"expected geometry.camera.Intrinsics, got {type(K).__name__}")
    return camera_rays(K, dtype=dtype, device=device).reshape(-1, 3)


def backproject_depth(depth: torch.Tensor, K: Intrinsics) -> torch.Tensor:
    """Camera-frame points ``[..., H*W, 3]`` from depth ``[..., H, W]`` (metres along z; 0 stays the zero point)."""
    return depth_to_points(depth, K).reshape(*depth.shape[:-2], -1, 3)


def constrain_to_rays(X: torch.Tensor, K: Intrinsics) -> torch.Tensor:
    """Replace every point by ``z·((u-cx)/fx, (v-cy)/fy, 1)`` of its own pixel (keep only its depth; §2).

    ``X [..., H*W, 3]`` in the camera frame of ``K``'s image.
    """
    if X.shape[-2] != K.height * K.width:
        raise ValueError(f"constrain_to_rays: pointmap has {X.shape[-2]} pixels but the intrinsics are for "
                         f"{K.width}x{K.height} = {K.width * K.height}")
    rays = pixel_rays(K, dtype=X.dtype, device=X.device)
    return X[..., 2:3] * rays
