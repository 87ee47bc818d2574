"""One export of a run folder: read it, choose the frames, place the points, write the images and the format.

Besides the format's files, ``DIR/export.json`` records what was exported (format, frames, images, where the
intrinsics came from, the camera, counts, the voxel edge); an existing ``DIR`` is written over only when it holds an
earlier export (its ``export.json``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import cv2

from export import FORMATS
from export.colmap import import_pycolmap, write_colmap
from export.errors import ExportError
from export.nerfstudio import write_nerfstudio
from export.points import keyframe_points, voxel_downsample
from export.run_folder import read_run_folder
from export.views import FramesMode, ImagesMode, Pinhole, load_images, pixel_map, select_views, working_intrinsics

Format = Literal["colmap", "nerfstudio"]
DEFAULT_MAX_POINTS = 200_000
"""``--max-points``: enough for a Gaussian-splat initialisation, small enough to write in seconds."""


@dataclass
class ExportResult:
    """What an export wrote."""

    out: Path
    """The export folder."""
    format: str
    """``colmap`` or ``nerfstudio``."""
    images: int
    """Images written."""
    points: int
    """Points written."""
    camera: Pinhole
    """The written images' camera (corner convention)."""
    intrinsics: str
    """``calibration`` or ``estimated``."""
    voxel: float
    """Voxel edge of the downsampling (world units; 0 = every point kept)."""
    notes: list[str] = field(default_factory=list)
    """What the user should know (an estimated focal, skipped frames)."""

    def message(self) -> str:
        """One line for the user."""
        return (f"{self.format} export of {self.images} images and {self.points} points in {self.out} (PINHOLE "
                f"{self.camera.width}x{self.camera.height}, f = {self.camera.fx:.2f} px, {self.intrinsics})")


def _prepare_out(out: Path, run_dir: Path) -> None:
    out, run_dir = out.resolve(), run_dir.resolve()
    if out == run_dir or (run_dir / "keyframes") in (out, *out.parents):
        raise ExportError(f"--out {out} must not be the run folder or inside its keyframes/: choose a folder of its "
                          "own (for example RUN_DIR/export-colmap)")
    if out.exists():
        if not out.is_dir():
            raise ExportError(f"--out {out} exists and is not a folder")
        if any(out.iterdir()):
            if not (out / "export.json").exists():
                raise ExportError(f"--out {out} exists and is not empty: choose another folder or remove it")
            for name in ("images", "sparse"):
                if (out / name).is_dir():
                    shutil.rmtree(out / name)
    out.mkdir(parents=True, exist_ok=True)


def export_run(run_dir: str | Path, *, out: str | Path, format: Format, frames: FramesMode = "keyframes",
               images: ImagesMode = "working", max_points: int = DEFAULT_MAX_POINTS,
               text: bool = False) -> ExportResult:
    """Export the run in ``run_dir`` (an ``online3r-app --out`` folder) into ``out`` as ``format``.

    ``frames``: ``keyframes`` or ``all`` (every tracked frame, read again from the run's input); ``images``:
    ``working`` (the tracker's resolution) or ``source`` (the input's, intrinsics scaled to it); ``max_points``
    caps the points (voxel downsampling); ``text`` writes COLMAP's text format instead of binary. Raises
    :class:`ExportError` for bad input (not a run, no keyframes, missing pycolmap, an input that cannot be read).
    """
    if format not in FORMATS:
        raise ExportError(f"--format must be one of {', '.join(FORMATS)}, got {format!r}")
    if format == "colmap":
        import_pycolmap()  # says how to install it before any work
    run_dir, out = Path(run_dir), Path(out)
    run = read_run_folder(run_dir)
    views = select_views(run, frames=frames)
    intr = working_intrinsics(run)
    size = load_images(run, views, images=images, frames=frames)
    pixels = pixel_map(run, images=images, source_size=size)
    camera = pixels.camera(intr.camera, width=size[0], height=size[1])
    points = voxel_downsample(keyframe_points(run.keyframes, intr.camera, conf_threshold=run.conf_threshold),
                              max_points=max_points)
    notes = []
    if intr.source == "estimated":
        why = "the run tracked without intrinsics" if not run.calibrated else "the run recorded no intrinsics"
        notes.append(f"{why}: the focal length ({camera.fx:.2f} px at {camera.width}x{camera.height}) is estimated "
                     "from the keyframes' pointmaps, the principal point is the image centre")
    if frames == "all":
        n_tracked = int(run.summary.get("frames", len(views)) or len(views))
        if n_tracked > len(views):
            notes.append(f"{n_tracked - len(views)} lost frame(s) are not exported")
    _prepare_out(out, run_dir)
    img_dir = out / "images"
    img_dir.mkdir(exist_ok=True)
    for v in views:
        assert v.rgb is not None
        if not cv2.imwrite(str(img_dir / v.name), cv2.cvtColor(v.rgb, cv2.COLOR_RGB2BGR)):
            raise ExportError(f"cannot write {img_dir / v.name}")
    result = ExportResult(out=out, format=format, images=len(views), points=len(points), camera=camera,
                          intrinsics=intr.source, voxel=points.voxel, notes=notes)
    record = {"run": str(run_dir.resolve()), "format": format, "frames": frames, "images_from": images,
              "images": len(views), "points": len(points), "voxel": points.voxel, "intrinsics": intr.source,
              "camera": asdict(camera), "pixel_convention": "top-left image corner at (0, 0)", "notes": notes}
    if format == "colmap":
        write_colmap(out, views, camera, points, pixels, text=text)
    else:
        write_nerfstudio(out, views, camera, points, extra={"intrinsics": intr.source, "run": str(run_dir)})
    (out / "export.json").write_text(json.dumps(record, indent=2))
    return result
