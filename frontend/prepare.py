"""Turn a source's ``FrameRecord`` into a tracker :class:`~frontend.keyframes.Frame` at the working resolution.

The image goes through the network's preprocessing (``model.preprocess_image``: long side to 512 or 224, centre
crop to patch multiples, intrinsics adjusted); depth, when present, gets the same resize (nearest neighbour, so no
depth is invented across edges) and crop. ``size=(W, H)`` instead resizes to exactly that size without cropping
(small test / diagnostic resolutions for the oracle predictor).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from frontend.errors import FrontendError
from frontend.keyframes import Frame
from geometry import sim3
from geometry.camera import Intrinsics
from model.preprocess import preprocess_image, target_geometry

__all__ = ["prepare_frame"]


def _pose(T: np.ndarray | None) -> torch.Tensor | None:
    if T is None:
        return None
    return sim3.from_matrix(torch.from_numpy(np.asarray(T, dtype=np.float64)))


def prepare_frame(record: object, *, size: int | tuple[int, int] = 512,
                  patch_size: int = 16) -> tuple[Frame, Intrinsics | None]:
    """``(frame, intrinsics at the working resolution or None)`` for a ``frontend.sources.FrameRecord``.

    ``size`` is 512 or 224 (the network's preprocessing) or an explicit ``(width, height)``.
    """
    rgb = record.rgb  # type: ignore[attr-defined]
    depth = record.depth  # type: ignore[attr-defined]
    K = record.intrinsics  # type: ignore[attr-defined]
    h0, w0 = rgb.shape[:2]
    if isinstance(size, tuple):
        W, H = int(size[0]), int(size[1])
        if W <= 2 or H <= 2:
            raise FrontendError(f"prepare_frame: size must be at least 3x3 pixels, got {W}x{H}")
        out_rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA) if (w0, h0) != (W, H) else rgb
        out_depth = (cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
                     if depth is not None and (w0, h0) != (W, H) else depth)
        out_K = K.resized(width=W, height=H) if K is not None else None
    else:
        pre = preprocess_image(rgb, size=size, intrinsics=K, patch_size=patch_size)
        out_rgb, out_K = pre.rgb, pre.intrinsics
        out_depth = None
        if depth is not None:
            (nw, nh), (left, top, right, bottom) = target_geometry(w0, h0, size=size, patch_size=patch_size)
            d = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST) if (nw, nh) != (w0, h0) else depth
            out_depth = np.ascontiguousarray(d[top:bottom, left:right])
    frame = Frame(frame_id=int(record.index), timestamp=float(record.timestamp),  # type: ignore[attr-defined]
                  rgb=torch.from_numpy(np.ascontiguousarray(out_rgb)),
                  depth=None if out_depth is None else torch.from_numpy(np.ascontiguousarray(out_depth)),
                  T_WC_gt=_pose(record.T_world_cam))  # type: ignore[attr-defined]
    return frame, out_K
