"""Image-folder reader: every image file in a folder, in natural sort order; timestamp = position in that order."""

from __future__ import annotations

import re
from pathlib import Path

from frontend.sources.base import FrameSource, RawFrame, SourceError, SourceOptions
from frontend.sources.imageio import IMAGE_EXTENSIONS, read_rgb


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers numerically: ``img2 < img10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    """Image files (by extension, hidden files excluded) directly in ``folder``, natural-sorted."""
    files = [p for p in folder.iterdir()
             if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=lambda p: natural_key(p.name))


class FolderSource(FrameSource):
    """Images in a folder; no depth, pose or intrinsics (unless a calibration file is given)."""

    kind = "folder"

    def __init__(self, path: Path, *, options: SourceOptions | None = None) -> None:
        super().__init__(path, options=options)
        if not self.path.exists():
            raise SourceError(f"image folder {self.path} does not exist")
        if not self.path.is_dir():
            raise SourceError(f"{self.path} is not a folder")
        self.files = list_images(self.path)
        if not self.files:
            raise SourceError(f"{self.path} contains no images ({', '.join(IMAGE_EXTENSIONS)}); "
                              "point to a folder of frames")

    def _entries(self) -> int:
        return len(self.files)

    def _read(self, i: int) -> RawFrame:
        f = self.files[i]
        return RawFrame(timestamp=float(i), rgb=read_rgb(f), name=f.name)
