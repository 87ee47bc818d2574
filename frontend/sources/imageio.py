"""Reading image and depth files into the project's conventions (RGB ``uint8 [H, W, 3]``, depth ``float32`` metres).

Grayscale, RGBA, 16-bit and float images are converted; files that cannot be decoded raise
:class:`~frontend.sources.base.FrameUnreadable` so that the source skips them with a warning.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from frontend.sources.base import FrameUnreadable

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
"""File extensions (lower case) treated as images by the folder reader and format detection."""


def to_rgb_uint8(image: np.ndarray, *, bgr: bool = True) -> np.ndarray:
    """Convert a decoded image to RGB ``uint8 [H, W, 3]``.

    Accepts ``[H, W]`` / ``[H, W, 1]`` grayscale (replicated), ``[H, W, 3]`` colour and ``[H, W, 4]`` with alpha
    (alpha dropped), in ``uint8``, ``uint16`` (scaled by 255/65535) or float (``[0, 1]``, clipped). ``bgr`` says the
    channel order is OpenCV's BGR(A). Raises ``ValueError`` for any other layout.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.dtype == np.uint8:
        pass
    elif img.dtype == np.uint16:
        img = ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    elif np.issubdtype(img.dtype, np.floating):
        img = (np.clip(np.nan_to_num(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    else:
        raise ValueError(f"unsupported image dtype {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"unsupported image shape {img.shape}")
    img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1] if bgr else img)


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as RGB ``uint8 [H, W, 3]``; raise :class:`FrameUnreadable` if it cannot be decoded."""
    if not path.is_file():
        raise FrameUnreadable(f"{path} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise FrameUnreadable(f"{path} cannot be decoded (corrupt or not an image)")
    try:
        return to_rgb_uint8(img)
    except ValueError as e:
        raise FrameUnreadable(f"{path}: {e}") from None


def read_depth(path: Path, *, scale: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """Read a 16-bit depth PNG as ``float32 [H, W]`` metres (``value / scale``); ``invalid`` raw values become 0.

    ``scale`` is the raw units per metre (TUM 5000, 7-Scenes / NRGBD 1000). Raises :class:`FrameUnreadable`.
    """
    if not path.is_file():
        raise FrameUnreadable(f"depth {path} does not exist")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise FrameUnreadable(f"depth {path} cannot be decoded")
    if raw.ndim == 3:
        raw = raw[:, :, 0]
    if not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise FrameUnreadable(f"depth {path}: unsupported dtype {raw.dtype}")
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        depth[raw == v] = 0.0
    depth[~np.isfinite(depth)] = 0.0
    return depth
