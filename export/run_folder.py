"""Reading a finished run's output folder (written by ``online3r-app``, see ``app/outputs.py``) for an export.

Read: ``summary.json`` (the run's ``config``: source, working size, ``calibrated``, ``output.conf_threshold``; and
``camera``: the source-to-working geometry and the intrinsics at the working size), ``keyframes/NNNNNN.{npz,png}``
(pointmap in the keyframe's camera frame, confidence, Sim(3) ``T_world_cam``, frame index, RGB image),
``trajectory.txt`` and ``frames.txt`` (every tracked frame's pose and its index in the input).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.keyframe_files import KeyframeFileError, keyframe_paths, read_keyframe_file
from evaluation.tum_io import TrajectoryFileError, read_tum
from export.errors import ExportError

DEFAULT_CONF_THRESHOLD = 1.5
"""``output.conf_threshold`` of ``online3r-app`` (used when a run's summary does not record it)."""


@dataclass
class Keyframe:
    """One keyframe of the run."""

    kf_id: int
    """Keyframe id (its file name)."""
    frame_index: int
    """Index of the frame that became the keyframe (its position in the input)."""
    timestamp: float
    """Seconds (the input's timestamps)."""
    T_world_cam: np.ndarray
    """Sim(3) ``[8]`` ``[t, q_xyzw, s]``, camera -> world."""
    rgb: np.ndarray
    """``uint8 [H, W, 3]`` working image."""
    pointmap: np.ndarray
    """``float32 [H, W, 3]`` in the keyframe's camera frame (OpenCV axes)."""
    conf: np.ndarray
    """``float32 [H, W]`` confidence."""


@dataclass
class Camera:
    """How the working images relate to the source (``summary.json`` ``camera``)."""

    source_size: tuple[int, int]
    """``(width, height)`` of the source frames."""
    resized: tuple[int, int]
    """``(width, height)`` the source frames were resized to."""
    crop: tuple[int, int, int, int]
    """``(left, top, width, height)`` of the working image inside the resized one."""
    intrinsics: tuple[float, float, float, float] | None
    """``(fx, fy, cx, cy)`` at the working size (integer pixel centres), None when the source had none."""


@dataclass
class RunFolder:
    """What an export needs from a run folder."""

    path: Path
    """The run folder."""
    keyframes: list[Keyframe]
    """Keyframes in id order (at least one)."""
    summary: dict[str, Any]
    """``summary.json``."""
    camera: Camera | None
    """The recorded camera geometry (None: a run written before it was recorded)."""
    calibrated: bool
    """The run tracked with the source's intrinsics."""
    conf_threshold: float
    """Points with confidence above this are part of the map (the run's ``output.conf_threshold``)."""

    @property
    def working_size(self) -> tuple[int, int]:
        """``(width, height)`` of the working images (the keyframes' images)."""
        h, w = self.keyframes[0].rgb.shape[:2]
        return w, h

    @property
    def source_config(self) -> dict[str, Any]:
        """The run's ``source`` config section (what ``online3r-app`` read frames from)."""
        return dict((self.summary.get("config") or {}).get("source") or {})

    @property
    def image_size(self) -> int:
        """The run's ``model.image_size`` (512, 224 or 0: the network size the frames were resized to)."""
        return int(((self.summary.get("config") or {}).get("model") or {}).get("image_size", 512))

    def tracked_frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(index [N], timestamp [N], T_world_cam [N, 7] TUM rows)`` of every frame tracked and not lost.

        Raises :class:`ExportError` when ``frames.txt`` or ``trajectory.txt`` is missing or they disagree.
        """
        traj, frames = self.path / "trajectory.txt", self.path / "frames.txt"
        if not frames.exists():
            raise ExportError(f"{self.path} has no frames.txt (runs written before exports existed lack it); "
                              "--frames all needs it: run again, or export --frames keyframes")
        try:
            ts, rows = read_tum(traj)
        except (TrajectoryFileError, OSError) as e:
            raise ExportError(f"cannot read {traj}: {e}") from e
        index, states = [], []
        for line in frames.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                parts = line.split()
                index.append(int(parts[0]))
                states.append(parts[3] if len(parts) > 3 else "")
        if len(index) != len(ts):
            raise ExportError(f"{frames} has {len(index)} frames but {traj} has {len(ts)}: the run folder is "
                              "inconsistent")
        keep = np.array([s != "lost" for s in states], bool)
        return np.asarray(index, np.int64)[keep], np.asarray(ts)[keep], np.asarray(rows)[keep]


def _read_summary(path: Path) -> dict[str, Any]:
    f = path / "summary.json"
    if not path.is_dir():
        raise ExportError(f"{path} is not a folder: give the output folder of an online3r-app run (--out)")
    if not f.exists():
        raise ExportError(f"{path} is not an Online3R run folder (no summary.json): give the output folder of an "
                          "online3r-app run (--out)")
    try:
        s = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise ExportError(f"{f} is unreadable ({e}): is {path} an Online3R run folder?") from e
    if not isinstance(s, dict):
        raise ExportError(f"{f} is not an Online3R run summary")
    return s


def _read_keyframe(npz: Path) -> Keyframe:
    try:
        f = read_keyframe_file(npz)
    except KeyframeFileError as e:
        raise ExportError(str(e)) from e
    if f.T_world_cam.shape != (8,):
        raise ExportError(f"{npz}: T_world_cam has shape {f.T_world_cam.shape}, not a Sim(3) [8]: a run written by "
                          "an older online3r-app; run it again to export it")
    if f.rgb is None:
        raise ExportError(f"{npz.with_suffix('.png')} is missing or does not match its pointmap {f.pointmap.shape[:2]}")
    return Keyframe(kf_id=f.kf_id, frame_index=f.frame_index, timestamp=f.timestamp, T_world_cam=f.T_world_cam,
                    rgb=f.rgb, pointmap=f.pointmap, conf=f.conf)


def _camera(summary: dict[str, Any]) -> Camera | None:
    c = summary.get("camera")
    if not isinstance(c, dict):
        return None
    try:
        k = c.get("intrinsics")
        return Camera(source_size=tuple(int(v) for v in c["source_size"]),  # type: ignore[arg-type]
                      resized=tuple(int(v) for v in c["resized"]),  # type: ignore[arg-type]
                      crop=tuple(int(v) for v in c["crop"]),  # type: ignore[arg-type]
                      intrinsics=None if k is None else tuple(float(v) for v in k))  # type: ignore[arg-type]
    except (KeyError, TypeError, ValueError) as e:
        raise ExportError(f"summary.json's camera entry is malformed ({e})") from e


def read_run_folder(path: str | Path) -> RunFolder:
    """Read ``path`` (an ``online3r-app --out`` folder). Raises :class:`ExportError` for a folder that is not a
    run or a run without keyframe files."""
    path = Path(path)
    summary = _read_summary(path)
    files = keyframe_paths(path / "keyframes")
    if not files:
        n = summary.get("keyframes", 0)
        why = ("it made no keyframe" if not n else
               f"it made {n} keyframe(s) but wrote no keyframe files (run with --output.keyframe-files True)")
        raise ExportError(f"{path} has nothing to export: {why}")
    keyframes = [_read_keyframe(f) for f in files]
    sizes = {kf.rgb.shape for kf in keyframes}
    if len(sizes) != 1:
        raise ExportError(f"{path}: keyframes of different sizes {sorted(sizes)}")
    cfg = summary.get("config") or {}
    conf_threshold = float((cfg.get("output") or {}).get("conf_threshold", DEFAULT_CONF_THRESHOLD))
    return RunFolder(path=path, keyframes=keyframes, summary=summary, camera=_camera(summary),
                     calibrated=bool(cfg.get("calibrated", False)), conf_threshold=conf_threshold)
