"""Pinhole cameras: intrinsics, and the adjustments that image resizing and cropping make to them.

Convention: OpenCV camera frame (x right, y down, z forward); pixel ``(u, v)`` = (column, row) with integer pixel
centres, so the principal point of a centred ``W x H`` image is ``((W - 1) / 2, (H - 1) / 2)`` only if the
calibration says so: we never add or subtract 0.5 implicitly.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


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
