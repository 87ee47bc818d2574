"""Format detection from a path, and construction of the matching reader."""

from __future__ import annotations

import re
from pathlib import Path

from frontend.sources.base import FrameSource, SourceError, SourceOptions
from frontend.sources.euroc import EurocSource, find_mav0
from frontend.sources.folder import FolderSource, list_images
from frontend.sources.live import CameraSource
from frontend.sources.nrgbd import NrgbdSource
from frontend.sources.sevenscenes import SevenScenesSource, find_sequence
from frontend.sources.tum import TumSource
from frontend.sources.video import VIDEO_EXTENSIONS, VideoSource

_CAMERA_RE = re.compile(r"^(?:camera:|cam:|webcam:?)?(\d*)$", re.IGNORECASE)


def camera_index(text: str) -> int | None:
    """The device index when ``text`` names a live camera (``camera:N``, ``webcam``, ``N``), else None."""
    t = text.strip()
    if t.lower() in ("webcam", "camera"):
        return 0
    m = _CAMERA_RE.match(t)
    if m and m.group(1) and not Path(t).exists():
        return int(m.group(1))
    return None


def detect_format(text: str) -> str:
    """Name of the format of ``text`` (see :data:`frontend.sources.base.FORMATS`); raises :class:`SourceError`."""
    if camera_index(text) is not None:
        return "camera"
    path = Path(text)
    if not path.exists():
        raise SourceError(f"input {text} does not exist; give a video file, an image folder, a dataset folder "
                          "or camera:N")
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTENSIONS:
            return "video"
        raise SourceError(f"{path} is a file but not a video ({', '.join(VIDEO_EXTENSIONS)}); "
                          "for images, pass their folder")
    if (path / "rgb.txt").is_file():
        return "tum"
    if find_mav0(path) is not None:
        return "euroc"
    if (path / "images").is_dir() and ((path / "poses.txt").is_file() or (path / "focal.txt").is_file()):
        return "nrgbd"
    if find_sequence(path) is not None:
        return "7scenes"
    if list_images(path):
        return "folder"
    raise SourceError(f"{path} is empty or holds no known layout (TUM rgb.txt, 7-Scenes seq-XX, NRGBD images/ + "
                      "poses.txt, EuRoC mav0/, or image files); pass --dataset-format to say which")


def make_source(kind: str, text: str, *, options: SourceOptions) -> FrameSource:
    """Construct the reader for ``kind`` on ``text``."""
    if kind == "camera":
        idx = camera_index(text)
        if idx is None:
            raise SourceError(f"{text!r} is not a camera; write camera:N (N = device index)")
        return CameraSource(idx, options=options)
    path = Path(text)
    if not path.exists():
        raise SourceError(f"input {text} does not exist")
    if kind == "tum":
        return TumSource(path, options=options)
    if kind == "7scenes":
        return SevenScenesSource(path, options=options)
    if kind == "nrgbd":
        return NrgbdSource(path, options=options)
    if kind == "euroc":
        return EurocSource(path, options=options)
    if kind == "video":
        return VideoSource(path, options=options)
    if kind == "folder":
        return FolderSource(path, options=options)
    raise SourceError(f"unknown source format {kind!r}")
