"""TUM RGB-D reader: ``rgb.txt`` (+ optional ``depth.txt``, ``groundtruth.txt``, ``calibration.txt``).

* Frames and timestamps come from ``rgb.txt`` (``timestamp path`` per line, ``#`` comments); timestamps are the
  file's own (seconds). Out-of-order lines are sorted (with a warning), repeated timestamps dropped.
* Depth: ``depth.txt`` associated by nearest timestamp within ``max_diff`` (0.02 s), 16-bit PNG / 5000 = metres.
* Ground truth: ``groundtruth.txt`` (TUM trajectory) associated by nearest timestamp within ``max_diff``.
* Intrinsics: ``calibration.yaml`` (the calibration-file format, as ``online3r-synth`` writes it) or
  ``calibration.txt`` (one line ``fx fy cx cy [distortion...]``, the ETH3D variant) if present, else the
  standard Freiburg calibration chosen by ``freiburg1|2|3`` or ``fr1|2|3`` in the folder name (640x480, with the
  fr1/fr2 distortion), else none. A calibration YAML given to :func:`open_source` overrides all of these.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from frontend.sources.association import associate_nearest
from frontend.sources.base import FrameSource, FrameUnreadable, RawFrame, SourceError, SourceOptions, sort_by_timestamp
from frontend.sources.calibration import load_calibration
from frontend.sources.imageio import read_depth, read_rgb
from frontend.sources.tum_io import TrajectoryFileError, read_tum_matrices
from geometry.camera import Intrinsics

log = logging.getLogger(__name__)

FREIBURG_INTRINSICS: dict[int, Intrinsics] = {
    1: Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    2: Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    3: Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480, ()),
}
"""The standard TUM RGB-D colour-camera calibrations (as used by MASt3R-SLAM), keyed by Freiburg number."""

TUM_DEPTH_SCALE = 5000.0
"""TUM depth PNG units per metre."""


def freiburg_number(path: Path) -> int | None:
    """1, 2 or 3 when a component of ``path`` names ``freiburgN`` / ``frN``, else None (the last match wins)."""
    found = None
    for part in path.resolve().parts:
        m = re.search(r"(?:freiburg|(?<![a-z])fr)([123])(?![0-9])", part.lower())
        if m:
            found = int(m.group(1))
    return found


def read_list_file(path: Path) -> tuple[list[float], list[str]]:
    """Parse a TUM ``rgb.txt`` / ``depth.txt``: ``(timestamps, relative paths)``; malformed lines are skipped
    with a warning. Raises :class:`SourceError` when the file is missing or has no valid line."""
    if not path.is_file():
        raise SourceError(f"{path} does not exist")
    ts: list[float] = []
    names: list[str] = []
    bad = 0
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            t = float(parts[0])
            if len(parts) < 2 or not np.isfinite(t):
                raise ValueError
        except ValueError:
            bad += 1
            log.warning("%s:%d: malformed line %r skipped (expected 'timestamp path')", path, n, s)
            continue
        ts.append(t)
        names.append(parts[1])
    if not ts:
        raise SourceError(f"{path} lists no frames ({bad} malformed line(s)); expected 'timestamp path' lines")
    return sort_by_timestamp(ts, names, what=str(path))


class TumSource(FrameSource):
    """A TUM RGB-D sequence folder."""

    kind = "tum"

    def __init__(self, path: Path, *, options: SourceOptions | None = None, max_diff: float = 0.02) -> None:
        super().__init__(path, options=options)
        if not self.path.is_dir():
            raise SourceError(f"TUM sequence folder {self.path} does not exist")
        self.max_diff = float(max_diff)
        self.timestamps, self.files = read_list_file(self.path / "rgb.txt")
        ts = np.asarray(self.timestamps)
        self.depth_files: list[str | None] = [None] * len(ts)
        dpath = self.path / "depth.txt"
        if dpath.is_file():
            dts, dnames = read_list_file(dpath)
            idx = associate_nearest(ts, np.asarray(dts), max_diff=self.max_diff)
            self.depth_files = [dnames[k] if k >= 0 else None for k in idx]
        self._gt: tuple[np.ndarray, np.ndarray] | None = None
        self.gt_poses: list[np.ndarray | None] = [None] * len(ts)
        gpath = self.path / "groundtruth.txt"
        if gpath.is_file():
            try:
                gts, gT = read_tum_matrices(gpath, what="ground-truth")
            except TrajectoryFileError as e:
                raise SourceError(str(e)) from None
            self._gt = (gts, gT)
            idx = associate_nearest(ts, gts, max_diff=self.max_diff)
            self.gt_poses = [gT[k] if k >= 0 else None for k in idx]
        self.native_intrinsics = self._find_intrinsics()

    def _find_intrinsics(self) -> Intrinsics | None:
        yaml_calib = self.path / "calibration.yaml"
        if yaml_calib.is_file():  # as written by online3r-synth
            c = load_calibration(yaml_calib)
            if c.width is None:
                try:
                    h, w = read_rgb(self.path / self.files[0]).shape[:2]
                except FrameUnreadable as e:
                    raise SourceError(f"{self.path}: cannot read the first frame to size {yaml_calib}: {e}") from None
                return c.intrinsics(width=w, height=h)
            return c.intrinsics(width=c.width, height=c.height)
        calib = self.path / "calibration.txt"
        if calib.is_file():
            try:
                vals = [float(v) for v in calib.read_text().split()]
            except ValueError:
                raise SourceError(f"{calib}: expected numbers 'fx fy cx cy [distortion...]'") from None
            if len(vals) < 4:
                raise SourceError(f"{calib}: expected at least 4 numbers 'fx fy cx cy'")
            try:
                h, w = read_rgb(self.path / self.files[0]).shape[:2]
            except FrameUnreadable as e:
                raise SourceError(f"{self.path}: cannot read the first frame to size calibration.txt: {e}") from None
            return Intrinsics(*vals[:4], w, h, tuple(vals[4:]))
        fr = freiburg_number(self.path)
        return FREIBURG_INTRINSICS[fr] if fr is not None else None

    def _entries(self) -> int:
        return len(self.files)

    def _read(self, i: int) -> RawFrame:
        rgb = read_rgb(self.path / self.files[i])
        depth = None
        if self.depth_files[i] is not None:
            depth = read_depth(self.path / self.depth_files[i], scale=TUM_DEPTH_SCALE)
            if depth.shape != rgb.shape[:2]:
                raise FrameUnreadable(f"depth {self.depth_files[i]} is {depth.shape}, colour is {rgb.shape[:2]}")
        return RawFrame(timestamp=self.timestamps[i], rgb=rgb, depth=depth, T_world_cam=self.gt_poses[i],
                        name=self.files[i])

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        return self._gt
