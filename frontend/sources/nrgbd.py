"""NRGBD (Neural RGB-D Surface Reconstruction) reader: ``images/imgN.png``, ``depth/depthN.png``, ``poses.txt``.

* ``poses.txt``: one 4x4 camera-to-world matrix per frame (4 lines each), in the OpenGL camera convention
  (x right, y up, z backwards); converted here to OpenCV axes (``T @ diag(1, -1, -1, 1)``). Matrices containing
  ``nan`` / ``inf`` mark frames without a valid pose (``T_world_cam = None``).
* Depth: 16-bit PNG in millimetres (0 = invalid), ``depth/depthN.png`` (or ``depth_filtered/``).
* Intrinsics: ``focal.txt`` (one number, the focal length in pixels) with the principal point at the image centre
  ``((W - 1) / 2, (H - 1) / 2)``; without it, none.
* Timestamp: the frame number N in the file name.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from frontend.sources.base import FrameSource, FrameUnreadable, RawFrame, SourceError, SourceOptions
from frontend.sources.imageio import read_depth, read_rgb
from geometry.camera import Intrinsics

log = logging.getLogger(__name__)

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplying an OpenGL camera-to-world pose by this gives the OpenCV camera-to-world pose."""

_IMG_RE = re.compile(r"^img(\d+)\.(png|jpg|jpeg)$", re.IGNORECASE)


def read_nrgbd_poses(path: Path) -> list[np.ndarray | None]:
    """Parse ``poses.txt``: a list of OpenCV camera-to-world ``[4, 4]`` matrices, ``None`` for invalid ones."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        try:
            vals = [float(v) for v in s.split()]
        except ValueError:
            raise SourceError(f"{path}:{n}: not a number in {s!r}") from None
        if len(vals) != 4:
            raise SourceError(f"{path}:{n}: expected 4 numbers per line (4 lines per 4x4 pose), got {len(vals)}")
        rows.append(vals)
    if len(rows) % 4:
        raise SourceError(f"{path}: {len(rows)} matrix rows is not a multiple of 4")
    poses: list[np.ndarray | None] = []
    for k in range(0, len(rows), 4):
        T = np.asarray(rows[k:k + 4], dtype=np.float64)
        poses.append(T @ GL_TO_CV if np.all(np.isfinite(T)) else None)
    return poses


class NrgbdSource(FrameSource):
    """One NRGBD scene folder."""

    kind = "nrgbd"

    def __init__(self, path: Path, *, options: SourceOptions | None = None) -> None:
        super().__init__(path, options=options)
        img_dir = self.path / "images"
        if not img_dir.is_dir():
            raise SourceError(f"{self.path} is not an NRGBD scene (no images/ folder)")
        frames = sorted((int(m.group(1)), p) for p in img_dir.iterdir() if (m := _IMG_RE.match(p.name)))
        if not frames:
            raise SourceError(f"{img_dir} holds no imgN.png files")
        self.numbers = [n for n, _ in frames]
        self.files = [p for _, p in frames]
        self.depth_dir = next((self.path / d for d in ("depth", "depth_filtered") if (self.path / d).is_dir()), None)
        self.poses: list[np.ndarray | None] = []
        ppath = self.path / "poses.txt"
        if ppath.is_file():
            self.poses = read_nrgbd_poses(ppath)
            if len(self.poses) < max(self.numbers) + 1:
                log.warning("%s: %d poses for frame numbers up to %d; later frames have no ground truth", ppath,
                            len(self.poses), max(self.numbers))
        focal = self.path / "focal.txt"
        if focal.is_file():
            try:
                f = float(focal.read_text().split()[0])
            except (ValueError, IndexError):
                raise SourceError(f"{focal}: expected one number (the focal length in pixels)") from None
            try:
                h, w = read_rgb(self.files[0]).shape[:2]
            except FrameUnreadable as e:
                raise SourceError(f"{self.path}: cannot read the first image to size the intrinsics: {e}") from None
            self.native_intrinsics = Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)

    def _entries(self) -> int:
        return len(self.files)

    def _pose(self, n: int) -> np.ndarray | None:
        return self.poses[n] if n < len(self.poses) else None

    def _read(self, i: int) -> RawFrame:
        n = self.numbers[i]
        rgb = read_rgb(self.files[i])
        depth = None
        if self.depth_dir is not None and (self.depth_dir / f"depth{n}.png").is_file():
            depth = read_depth(self.depth_dir / f"depth{n}.png", scale=1000.0)
            if depth.shape != rgb.shape[:2]:
                raise FrameUnreadable(f"depth{n}.png is {depth.shape}, colour is {rgb.shape[:2]}")
        return RawFrame(timestamp=float(n), rgb=rgb, depth=depth, T_world_cam=self._pose(n), name=self.files[i].name)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        pairs = [(float(n), T) for n in self.numbers if (T := self._pose(n)) is not None]
        if not pairs:
            return None
        return np.asarray([t for t, _ in pairs]), np.stack([T for _, T in pairs])
