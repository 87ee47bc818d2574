"""The exported cameras and images: which frames, their poses, the images written and the one pinhole camera.

Pixel conventions: the project's pixels have integer centres (``docs``: OpenCV); COLMAP and nerfstudio put the
image's top-left corner at ``(0, 0)``, so pixel ``(u, v)`` is at ``(u + 0.5, v + 0.5)`` there. :class:`Pinhole`
is in the exported (corner) convention; :class:`PixelMap` takes a working-image pixel to the written image.
Scaling to the source resolution is exact in the corner convention: the working image is the source resized by
``(sx, sy)`` and cropped at ``(left, top)``, so a working point ``x`` is at ``(x + left) / sx`` in the source.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from export.errors import ExportError
from export.focal import estimate_focal
from export.run_folder import RunFolder
from frontend.ingest import Resize, apply_resize, plan_resize
from frontend.sources import SourceError, open_source
from geometry import sim3
from geometry.host import to_numpy

FramesMode = Literal["keyframes", "all"]
ImagesMode = Literal["working", "source"]


@dataclass(frozen=True)
class Pinhole:
    """A PINHOLE camera in the corner convention (COLMAP, nerfstudio): pixel ``(u, v)``'s centre is at
    ``(u + 0.5, v + 0.5)``."""

    width: int
    """Image width, pixels."""
    height: int
    """Image height, pixels."""
    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point x (corner convention), pixels."""
    cy: float
    """Principal point y (corner convention), pixels."""

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """``[N, 2]`` corner-convention coordinates of camera-frame points ``[N, 3]`` (OpenCV axes)."""
        p = np.asarray(p_cam, np.float64)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], 1)


@dataclass(frozen=True)
class PixelMap:
    """Working-image pixel -> written-image coordinates: ``x = (u + 0.5 + left) * scale_x`` (likewise y)."""

    left: float = 0.0
    """Crop offset x of the working image in the resized source, pixels."""
    top: float = 0.0
    """Crop offset y, pixels."""
    scale_x: float = 1.0
    """Written width / resized width."""
    scale_y: float = 1.0
    """Written height / resized height."""

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``[N, 2]`` corner-convention coordinates in the written image of working pixels ``u, v [N]``."""
        return np.stack([(np.asarray(u, np.float64) + 0.5 + self.left) * self.scale_x,
                         (np.asarray(v, np.float64) + 0.5 + self.top) * self.scale_y], 1)

    def camera(self, work: Pinhole, *, width: int, height: int) -> Pinhole:
        """The written images' camera for the working camera ``work`` (corner convention)."""
        return Pinhole(width=width, height=height, fx=work.fx * self.scale_x, fy=work.fy * self.scale_y,
                       cx=(work.cx + self.left) * self.scale_x, cy=(work.cy + self.top) * self.scale_y)


@dataclass
class View:
    """One exported image."""

    name: str
    """File name inside ``images/``."""
    frame_index: int
    """The frame's index in the input."""
    kf_row: int
    """Row of its keyframe in ``RunFolder.keyframes``, -1 for a frame that is not a keyframe."""
    R_world_cam: np.ndarray
    """``[3, 3]`` rotation camera -> world (OpenCV camera axes)."""
    t_world_cam: np.ndarray
    """``[3]`` camera centre in the world."""
    rgb: np.ndarray | None = None
    """``uint8 [H, W, 3]`` image to write (filled by :func:`load_images`)."""

    def cam_from_world(self, xyz: np.ndarray) -> np.ndarray:
        """World points ``[N, 3]`` in this camera's (unscaled) frame."""
        return (np.asarray(xyz, np.float64) - self.t_world_cam) @ self.R_world_cam


@dataclass
class Intrinsics:
    """The working camera and where it came from."""

    camera: Pinhole
    """At the working size, corner convention."""
    source: Literal["calibration", "estimated"]
    """``calibration``: the run's intrinsics; ``estimated``: a focal estimated from the keyframes' pointmaps."""


def working_intrinsics(run: RunFolder) -> Intrinsics:
    """The run's calibration at the working size (calibrated runs), else a focal estimated from the keyframes'
    pointmaps (:func:`export.focal.estimate_focal`) with the principal point at the image centre."""
    W, H = run.working_size
    k = run.camera.intrinsics if run.camera is not None else None
    if run.calibrated and k is not None:
        fx, fy, cx, cy = k
        return Intrinsics(Pinhole(W, H, fx, fy, cx + 0.5, cy + 0.5), "calibration")
    pms = np.stack([kf.pointmap for kf in run.keyframes])
    confs = np.stack([kf.conf for kf in run.keyframes])
    f = estimate_focal(pms, confs, cx=(W - 1) / 2, cy=(H - 1) / 2, min_conf=run.conf_threshold)
    return Intrinsics(Pinhole(W, H, f, f, W / 2, H / 2), "estimated")


def _rigid(T8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R [3, 3], t [3])`` of a Sim(3) ``[8]`` or TUM row ``[7]`` (the scale does not move the camera)."""
    T = np.asarray(T8, np.float64).reshape(-1)
    q = T[3:7] / np.linalg.norm(T[3:7])
    return to_numpy(sim3.quat_to_rotmat(torch.from_numpy(q))), T[:3].copy()


def select_views(run: RunFolder, *, frames: FramesMode) -> list[View]:
    """The exported frames in index order: every keyframe, or every tracked frame that was not lost (a keyframe's
    frame keeps its keyframe pose, which its map points were placed with)."""
    kf_of_frame = {kf.frame_index: row for row, kf in enumerate(run.keyframes)}
    views = []
    if frames == "keyframes":
        for row, kf in enumerate(run.keyframes):
            R, t = _rigid(kf.T_world_cam)
            views.append(View(f"frame_{kf.frame_index:06d}.png", kf.frame_index, row, R, t))
        return views
    if frames != "all":
        raise ExportError(f"--frames must be keyframes or all, got {frames!r}")
    index, _, rows = run.tracked_frames()
    for i, row in zip(index.tolist(), rows, strict=True):
        kf_row = kf_of_frame.get(i, -1)
        R, t = _rigid(run.keyframes[kf_row].T_world_cam if kf_row >= 0 else row)
        views.append(View(f"frame_{i:06d}.png", i, kf_row, R, t))
    return views


def _source_frames(run: RunFolder, wanted: set[int]) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, rgb)`` of the input's frames whose index is in ``wanted``, read again from the run's input."""
    src = run.source_config
    if src.get("camera") is not None:
        raise ExportError("the run read a live camera, whose frames cannot be read again: export with "
                          "--frames keyframes --images working")
    path, kind = (src["video"], "video") if src.get("video") else (src.get("dataset"), src.get("dataset_format"))
    if not path:
        raise ExportError("the run's summary.json does not name its input (config.source): cannot read its frames "
                          "again; export with --frames keyframes --images working")
    try:
        source = open_source(path, kind=kind or "auto", stride=int(src.get("stride") or 1),
                             max_frames=src.get("max_frames"), calibration=src.get("calib"))
    except SourceError as e:
        raise ExportError(f"cannot read the run's input again ({e}); export with --frames keyframes "
                          "--images working") from e
    last = max(wanted)
    try:
        for index, rec in enumerate(source):
            if index in wanted:
                yield index, rec.rgb
            if index >= last:
                return
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()
    raise ExportError(f"the run's input {path} ended before frame {last}: has it changed since the run?")


def pixel_map(run: RunFolder, *, images: ImagesMode, source_size: tuple[int, int] | None = None) -> PixelMap:
    """Working pixels -> written images: the identity for ``working``, the inverse of the run's resize and crop for
    ``source`` (recorded in ``summary.json``; planned again from ``source_size`` for older runs)."""
    if images == "working":
        return PixelMap()
    if images != "source":
        raise ExportError(f"--images must be working or source, got {images!r}")
    cam = run.camera
    if cam is not None:
        sw, sh = cam.source_size
        plan = Resize(cam.resized, cam.crop)
    else:
        if source_size is None:
            raise ExportError("internal: the source size is needed to plan the resize")
        sw, sh = source_size
        plan = plan_resize(sw, sh, size=run.image_size)
    (rw, rh), (left, top, cw, ch) = plan.resized, plan.crop
    if (cw, ch) != run.working_size:
        raise ExportError(f"the run's working images are {run.working_size} but its input resizes to {(cw, ch)}: "
                          "has the input changed since the run?")
    return PixelMap(left=left, top=top, scale_x=sw / rw, scale_y=sh / rh)


def load_images(run: RunFolder, views: list[View], *, images: ImagesMode, frames: FramesMode) -> tuple[int, int]:
    """Fill every view's ``rgb`` and return the written ``(width, height)``.

    Keyframes at the working size come from the run folder; other frames and source-size images are read again
    from the run's input (the working ones resized and cropped as the run did)."""
    if images == "working" and frames == "keyframes":
        for v in views:
            v.rgb = run.keyframes[v.kf_row].rgb
        return run.working_size
    by_index = {v.frame_index: v for v in views}
    plan: Resize | None = None
    size: tuple[int, int] | None = None
    for index, rgb in _source_frames(run, set(by_index)):
        h0, w0 = rgb.shape[:2]
        if run.camera is not None and (w0, h0) != tuple(run.camera.source_size):
            raise ExportError(f"the run's input frames are now {w0}x{h0}, the run read "
                              f"{run.camera.source_size[0]}x{run.camera.source_size[1]}: has the input changed?")
        if images == "working":
            if plan is None:
                plan = (Resize(run.camera.resized, run.camera.crop) if run.camera is not None
                        else plan_resize(w0, h0, size=run.image_size))
            rgb, _, _ = apply_resize(rgb, plan)
        by_index[index].rgb = rgb
        size = (rgb.shape[1], rgb.shape[0])
    if size is None or any(v.rgb is None for v in views):
        raise ExportError("some frames could not be read again from the run's input")
    if images == "working" and size != run.working_size:
        raise ExportError(f"the input's frames resize to {size}, the run's keyframes are {run.working_size}: has "
                          "the input changed since the run?")
    return size
