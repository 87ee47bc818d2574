"""COLMAP model writer: ``DIR/sparse/0/{cameras,images,points3D}.bin`` (``.txt`` with ``text=True``) through pycolmap.

One PINHOLE camera shared by every image; each image's pose is COLMAP's ``cam_from_world`` (world -> camera, the
inverse of the run's ``T_world_cam`` without its scale); each point's track names the image and the 2D point
(its keyframe pixel, corner convention) it comes from. pycolmap 4 also writes ``rigs`` and ``frames`` files (one
trivial rig, one frame per image), which older readers ignore.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from export.errors import ExportError
from export.points import MapPoints
from export.views import Pinhole, PixelMap, View

INSTALL_HINT = ("--format colmap needs pycolmap: install it with  pip install 'online3r[export]'  (or  pip install "
                "pycolmap)")
"""What to tell a user without pycolmap."""


def import_pycolmap() -> Any:
    """The ``pycolmap`` module, or :class:`ExportError` saying how to install it."""
    try:
        import pycolmap  # lazy: an optional dependency (the ``export`` extra), only --format colmap needs it
    except ImportError as e:
        raise ExportError(INSTALL_HINT) from e
    return pycolmap


def build_reconstruction(views: list[View], camera: Pinhole, points: MapPoints, pixels: PixelMap) -> Any:
    """The ``pycolmap.Reconstruction`` of ``views`` (image ids 1..N in order), ``camera`` (id 1) and ``points``."""
    pycolmap = import_pycolmap()
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                          params=[camera.fx, camera.fy, camera.cx, camera.cy], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    image_of_row = {v.kf_row: i + 1 for i, v in enumerate(views) if v.kf_row >= 0}
    # per image, the points whose keyframe it is, in point order: their 2D points are that image's keypoints
    point_ids_of_image: dict[int, np.ndarray] = {}
    for row, image_id in image_of_row.items():
        point_ids_of_image[image_id] = np.nonzero(points.kf_row == row)[0]
    for i, view in enumerate(views):
        image_id = i + 1
        idx = point_ids_of_image.get(image_id, np.zeros(0, np.int64))
        xy = pixels(points.u[idx], points.v[idx]) if len(idx) else np.zeros((0, 2))
        image = pycolmap.Image(name=view.name, keypoints=xy, camera_id=1, image_id=image_id)
        R_cw = view.R_world_cam.T
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw), -R_cw @ view.t_world_cam)
        rec.add_image_with_trivial_frame(image, pose)
    slot = np.full(len(points), -1, np.int64)  # a point's 2D index in its image
    for idx in point_ids_of_image.values():
        slot[idx] = np.arange(len(idx))
    for p in range(len(points)):
        track = pycolmap.Track()
        image_id = image_of_row.get(int(points.kf_row[p]))
        if image_id is not None:
            track.add_element(image_id, int(slot[p]))
        rec.add_point3D(points.xyz[p], track, points.rgb[p])
    return rec


def write_colmap(out: Path, views: list[View], camera: Pinhole, points: MapPoints, pixels: PixelMap, *,
                 text: bool = False) -> Path:
    """Write the model into ``out/sparse/0`` (binary, or text with ``text=True``); returns that folder. The images
    themselves are written by the caller into ``out/images``."""
    rec = build_reconstruction(views, camera, points, pixels)
    model = out / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    try:
        if text:
            rec.write_text(str(model))
        else:
            rec.write_binary(str(model))
    except Exception as e:  # pycolmap raises its own types for I/O failures
        raise ExportError(f"cannot write the COLMAP model into {model}: {e}") from e
    return model
