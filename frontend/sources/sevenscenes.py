"""7-Scenes reader: ``seq-XX/frame-NNNNNN.color.(png|jpg)``, ``.depth.png`` (mm), ``.pose.txt`` (4x4 cam->world).

The path is a ``seq-XX`` folder or a scene folder (then ``seq-01``, or the first ``seq-*`` folder, is read).
Gaps in the numbering are allowed; the timestamp is the frame number in the file name. Depth is millimetres with
0 and 65535 invalid. Intrinsics: ``camera-intrinsics.txt`` (a 3x3 matrix, in the sequence or scene folder) if
present, else the usual fx = fy = 585, cx = 320, cy = 240 at 640x480.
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

SEVEN_SCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
"""The usual approximate 7-Scenes colour intrinsics."""

_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def has_7scenes_frames(folder: Path) -> bool:
    """True when ``folder`` directly holds ``frame-N.color.*`` files."""
    return folder.is_dir() and any(_FRAME_RE.match(p.name) for p in folder.iterdir())


def find_sequence(path: Path) -> Path | None:
    """The ``seq-XX`` folder to read for ``path`` (itself, ``seq-01``, or the first ``seq-*``), or None."""
    if has_7scenes_frames(path):
        return path
    if not path.is_dir():
        return None
    seqs = sorted(p for p in path.iterdir() if p.is_dir() and p.name.startswith("seq-"))
    for s in seqs:
        if s.name == "seq-01" and has_7scenes_frames(s):
            return s
    for s in seqs:
        if has_7scenes_frames(s):
            return s
    return None


def read_matrix_file(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated matrix file of the given shape, float64; raises ``ValueError``."""
    vals = np.array([float(v) for v in path.read_text().split()], dtype=np.float64)
    if vals.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: expected {shape[0]}x{shape[1]} numbers, got {vals.size}")
    return vals.reshape(shape)


def read_pose(path: Path) -> np.ndarray | None:
    """A 7-Scenes ``pose.txt`` as ``float64 [4, 4]`` with its rotation re-orthonormalised (nearest rotation, SVD);
    None (with a warning) when missing, malformed, non-finite or a reflection."""
    if not path.is_file():
        return None
    try:
        T = read_matrix_file(path, (4, 4))
    except (ValueError, OSError, UnicodeDecodeError) as e:
        log.warning("7-Scenes pose %s unreadable (%s); frame has no ground truth", path, e)
        return None
    if not np.all(np.isfinite(T)) or np.abs(T[:3, :3]).max() > 1.5:
        log.warning("7-Scenes pose %s is invalid; frame has no ground truth", path)
        return None
    # The files' rotations are orthonormal to about 1e-3 only; project onto SO(3) (SVD) so that every consumer
    # (oracle predictor, ATE with evo, Sim(3) conversions) gets a valid rotation.
    U, _, Vt = np.linalg.svd(T[:3, :3])
    if np.linalg.det(U @ Vt) < 0:
        log.warning("7-Scenes pose %s has a reflection, not a rotation; frame has no ground truth", path)
        return None
    T = T.copy()
    T[:3, :3] = U @ Vt
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


class SevenScenesSource(FrameSource):
    """One 7-Scenes sequence."""

    kind = "7scenes"

    def __init__(self, path: Path, *, options: SourceOptions | None = None) -> None:
        super().__init__(path, options=options)
        if not self.path.exists():
            raise SourceError(f"7-Scenes folder {self.path} does not exist")
        seq = find_sequence(self.path)
        if seq is None:
            raise SourceError(f"{self.path} holds no 7-Scenes frames (seq-XX/frame-NNNNNN.color.png|jpg)")
        self.sequence = seq
        frames = []
        for p in seq.iterdir():
            m = _FRAME_RE.match(p.name)
            if m:
                frames.append((int(m.group(1)), p))
        frames.sort()
        nums = [n for n, _ in frames]
        if len(set(nums)) != len(nums):
            raise SourceError(f"{seq}: the same frame number appears with two colour files (png and jpg); keep one")
        self.numbers = nums
        self.files = [p for _, p in frames]
        self.native_intrinsics = self._find_intrinsics()

    def _find_intrinsics(self) -> Intrinsics:
        for folder in (self.sequence, self.sequence.parent):
            f = folder / "camera-intrinsics.txt"
            if f.is_file():
                try:
                    K = read_matrix_file(f, (3, 3))
                except (ValueError, OSError) as e:
                    raise SourceError(f"{f}: expected a 3x3 camera matrix ({e})") from None
                return Intrinsics.from_K(K, width=640, height=480)
        return SEVEN_SCENES_INTRINSICS

    def _entries(self) -> int:
        return len(self.files)

    def _stem(self, i: int) -> Path:
        return self.sequence / f"frame-{self.numbers[i]:06d}"

    def _read(self, i: int) -> RawFrame:
        rgb = read_rgb(self.files[i])
        stem = self._stem(i)
        depth = None
        dpath = stem.with_name(stem.name + ".depth.png")
        if dpath.is_file():
            depth = read_depth(dpath, scale=1000.0, invalid=(0, 65535))
            if depth.shape != rgb.shape[:2]:
                raise FrameUnreadable(f"{dpath.name} is {depth.shape}, colour is {rgb.shape[:2]}")
        pose = read_pose(stem.with_name(stem.name + ".pose.txt"))
        return RawFrame(timestamp=float(self.numbers[i]), rgb=rgb, depth=depth, T_world_cam=pose,
                        name=self.files[i].name)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        ts, Ts = [], []
        for i, n in enumerate(self.numbers):
            stem = self._stem(i)
            T = read_pose(stem.with_name(stem.name + ".pose.txt"))
            if T is not None:
                ts.append(float(n))
                Ts.append(T)
        if not ts:
            return None
        return np.asarray(ts), np.stack(Ts)
