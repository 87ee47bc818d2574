"""Rendering API: RGB and exact depth of a :class:`~synth.scene.Scene` seen by a pinhole camera.

This is the on-the-fly interface for training (``build_scene`` -> ``camera_path`` -> ``render``): frames with exact
depth and pose, from which pointmaps and correspondences follow. Intrinsics are pinhole (distortion ignored); pixel
``(u, v)`` has its ray through ``((u - cx)/fx, (v - cy)/fy, 1)`` (integer pixel centres, OpenCV axes).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from geometry.camera import Intrinsics, camera_rays
from synth.raycast import cast_frames, shade
from synth.scene import Scene


@dataclass
class RenderOutput:
    """Rendered frames."""

    rgb: np.ndarray
    """Colour ``uint8 [B, H, W, 3]`` (or ``[H, W, 3]`` for a single pose)."""
    depth: np.ndarray
    """Depth along the camera z axis, ``float32 [B, H, W]`` metres (every pixel is valid: rooms are closed)."""
    face: np.ndarray
    """Index of the face seen at each pixel, ``int16 [B, H, W]`` (numbering in :mod:`synth.raycast`)."""


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` torch intra-op threads, then restore the previous count.

    Rendering is made of many small tensor operations; on a busy 2-core machine one thread is several times faster
    than two. The thread count is process-wide: do not use this while other threads run torch work.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def default_intrinsics(width: int = 224, height: int = 160, *, hfov_deg: float = 65.0) -> Intrinsics:
    """Square-pixel pinhole intrinsics with the given horizontal field of view, principal point at the centre."""
    if width < 2 or height < 2:
        raise ValueError(f"image size must be at least 2x2, got {width}x{height}")
    f = (width / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    return Intrinsics(float(f), float(f), (width - 1) / 2, (height - 1) / 2, int(width), int(height))


def render(scene: Scene, *, T_world_cam: np.ndarray, intrinsics: Intrinsics, batch: int = 4,
           noise: float = 0.0, noise_seed: int = 0) -> RenderOutput:
    """Render ``scene`` from camera-to-world pose(s) ``T_world_cam`` (``[4, 4]`` or ``[B, 4, 4]``, rigid).

    ``batch`` frames are cast at once (memory ~ batch x H x W x boxes); ``noise`` adds Gaussian noise of that std
    (in [0, 1] units) to the colour, deterministically from ``noise_seed``. Single-pose input gives unbatched output.
    """
    T = np.asarray(T_world_cam, dtype=np.float64)
    single = T.ndim == 2
    T = T[None] if single else T
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must be [4, 4] or [B, 4, 4], got {T.shape}")
    tensors = scene.tensors()
    rays = camera_rays(intrinsics, dtype=torch.float32)
    h, w = intrinsics.height, intrinsics.width
    rgbs, depths, faces = [], [], []
    gen = torch.Generator().manual_seed(int(noise_seed)) if noise > 0 else None
    k = intrinsics
    with torch.no_grad():
        for b0 in range(0, len(T), max(1, batch)):
            Tb = torch.as_tensor(T[b0:b0 + batch], dtype=torch.float32)
            nb = len(Tb)
            hits = cast_frames(Tb, rays, tensors, fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy)
            col = shade(hits, tensors)
            if gen is not None:
                col = col + noise * torch.randn(col.shape, generator=gen)
            rgbs.append((col.clamp(0, 1) * 255 + 0.5).to(torch.uint8).reshape(nb, h, w, 3))
            depths.append(hits.t.reshape(nb, h, w))
            faces.append(hits.face.to(torch.int16).reshape(nb, h, w))
    rgb = torch.cat(rgbs).numpy()
    depth = torch.cat(depths).numpy().astype(np.float32)
    face = torch.cat(faces).numpy()
    if single:
        return RenderOutput(rgb[0], depth[0], face[0])
    return RenderOutput(rgb, depth, face)
