"""Reading viewer screenshots in tests: count pixels near a colour inside a region."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def load_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"screenshot {path} is not a readable PNG"
    return img[..., ::-1]


def count_colour(img: np.ndarray, rgb, *, tol: int = 40, x0: int = 0, x1: int | None = None) -> int:
    """Pixels within ``tol`` (max abs per channel) of ``rgb`` in columns ``x0:x1``."""
    region = img[:, x0:x1].astype(np.int16)
    return int((np.abs(region - np.asarray(rgb, np.int16)).max(axis=-1) <= tol).sum())
