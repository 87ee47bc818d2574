"""A run folder's per-keyframe files, ``keyframes/NNNNNN.npz`` and ``keyframes/NNNNNN.png``: written once, read once.

``online3r-app`` writes them (``app/outputs.py``); the viewer (``viewer/run_files.py``) and the exporters
(``export/run_folder.py``) read them through :func:`read_keyframe_file`, each turning :class:`KeyframeFileError`
into its own error.

``NNNNNN.npz`` holds ``pointmap`` (``float32 [H, W, 3]``, the keyframe's camera frame, OpenCV axes), ``conf``
(``float32 [H, W]``), ``T_world_cam`` (Sim(3) ``[8]`` ``[tx, ty, tz, qx, qy, qz, qw, s]``, camera -> world; older
writers stored a ``[4, 4]`` matrix, returned as its 16 values), ``timestamp`` (seconds) and ``frame_index`` (the
frame's position in the input). ``NNNNNN.png`` is the keyframe's RGB working image (stored BGR, as OpenCV writes).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

REQUIRED = ("pointmap", "conf", "T_world_cam")
"""Arrays every keyframe file has."""


class KeyframeFileError(ValueError):
    """A keyframe file is missing, unreadable or malformed; the message names the file and what is wrong."""


@dataclass
class KeyframeFile:
    """One keyframe as its files hold it."""

    kf_id: int
    """Keyframe id: the number in the file name."""
    pointmap: np.ndarray
    """``float32 [H, W, 3]`` in the keyframe's camera frame."""
    conf: np.ndarray
    """``float32 [H, W]`` confidence."""
    T_world_cam: np.ndarray
    """``float64 [8]`` Sim(3), camera -> world (``[16]``, a row-major 4x4 matrix, from older writers)."""
    frame_index: int
    """Index of the frame that became the keyframe; -1 when the file does not record it."""
    timestamp: float
    """Seconds; NaN when the file does not record it."""
    rgb: np.ndarray | None
    """``uint8 [H, W, 3]`` RGB image; None when the PNG is missing, unreadable or of another size."""


def keyframe_paths(kdir: Path) -> list[Path]:
    """The ``NNNNNN.npz`` files of a ``keyframes/`` folder in id order (empty when the folder does not exist)."""
    kdir = Path(kdir)
    return sorted(p for p in kdir.glob("*.npz") if p.stem.isdigit()) if kdir.is_dir() else []


def write_keyframe_files(kdir: Path, kf_id: int, *, rgb: np.ndarray, pointmap: np.ndarray, conf: np.ndarray,
                         T_world_cam: np.ndarray, timestamp: float, frame_index: int) -> None:
    """Write ``kdir/NNNNNN.png`` and ``kdir/NNNNNN.npz`` for one keyframe (shapes as in :class:`KeyframeFile`)."""
    stem = Path(kdir) / f"{kf_id:06d}"
    cv2.imwrite(str(stem.with_suffix(".png")), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    np.savez(stem.with_suffix(".npz"), pointmap=pointmap, conf=conf, T_world_cam=T_world_cam,
             timestamp=np.float64(timestamp), frame_index=np.int64(frame_index))


def read_keyframe_file(npz: Path) -> KeyframeFile:
    """Read one keyframe's ``.npz`` and the ``.png`` beside it. Raises :class:`KeyframeFileError`."""
    npz = Path(npz)
    try:
        with np.load(npz, allow_pickle=False) as d:
            missing = [k for k in REQUIRED if k not in d.files]
            if missing:
                raise KeyframeFileError(f"{npz} lacks {missing}; was it written by online3r-app?")
            pm = np.asarray(d["pointmap"], np.float32)
            conf = np.asarray(d["conf"], np.float32)
            T = np.asarray(d["T_world_cam"], np.float64).reshape(-1)
            frame_index = int(d["frame_index"]) if "frame_index" in d.files else -1
            timestamp = float(d["timestamp"]) if "timestamp" in d.files else float("nan")
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        if isinstance(e, KeyframeFileError):
            raise
        raise KeyframeFileError(f"cannot read keyframe file {npz}: {e}") from e
    if pm.ndim != 3 or pm.shape[2] != 3 or conf.shape != pm.shape[:2] or T.shape not in ((8,), (16,)):
        raise KeyframeFileError(f"{npz}: unexpected shapes pointmap {pm.shape}, conf {conf.shape}, "
                                f"T_world_cam {T.shape}")
    png = npz.with_suffix(".png")
    bgr = cv2.imread(str(png), cv2.IMREAD_COLOR) if png.exists() else None
    rgb = None if bgr is None or bgr.shape[:2] != pm.shape[:2] else np.ascontiguousarray(bgr[..., ::-1])
    kf_id = int(npz.stem) if npz.stem.isdigit() else -1
    return KeyframeFile(kf_id=kf_id, pointmap=pm, conf=conf, T_world_cam=T, frame_index=frame_index,
                        timestamp=timestamp, rgb=rgb)
