"""nerfstudio dataset writer: ``DIR/transforms.json``, ``DIR/sparse_pc.ply`` (the images go into ``DIR/images``).

nerfstudio's data convention: ``transform_matrix`` is camera-to-world with OpenGL camera axes (x right, y up, z
back, the camera looks along -z), i.e. OpenCV's camera with its y and z axes flipped; intrinsics ``fl_x fl_y cx cy
w h`` in pixels with the image's top-left corner at ``(0, 0)`` (the corner convention of :class:`Pinhole`), given
once for every frame; ``camera_model`` ``OPENCV`` with zero distortion; ``ply_file_path`` names the initial points
(binary PLY, float32 ``x y z``, uint8 ``red green blue``, world frame).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.ply import write_ply
from export.points import MapPoints
from export.views import Pinhole, View

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])
"""Camera axes OpenCV (x right, y down, z forward) -> OpenGL (x right, y up, z back); its own inverse."""


def opengl_camera_to_world(view: View) -> np.ndarray:
    """``[4, 4]`` camera-to-world of ``view`` with OpenGL camera axes."""
    M = np.eye(4)
    M[:3, :3] = view.R_world_cam @ OPENCV_TO_OPENGL
    M[:3, 3] = view.t_world_cam
    return M


def transforms(views: list[View], camera: Pinhole, *, ply_name: str = "sparse_pc.ply",
               extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``transforms.json`` content (``extra`` is added under ``online3r``; nerfstudio ignores it)."""
    out: dict[str, Any] = {
        "camera_model": "OPENCV",
        "fl_x": camera.fx, "fl_y": camera.fy, "cx": camera.cx, "cy": camera.cy,
        "w": camera.width, "h": camera.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": [{"file_path": f"images/{v.name}", "transform_matrix": opengl_camera_to_world(v).tolist(),
                    "frame_index": v.frame_index} for v in views],
        "ply_file_path": ply_name,
    }
    if extra:
        out["online3r"] = extra
    return out


def write_nerfstudio(out: Path, views: list[View], camera: Pinhole, points: MapPoints, *,
                     extra: dict[str, Any] | None = None) -> Path:
    """Write ``out/transforms.json`` and ``out/sparse_pc.ply``; returns the transforms file. The images are written
    by the caller into ``out/images``."""
    write_ply(out / "sparse_pc.ply", points.xyz.astype(np.float32), points.rgb)
    path = out / "transforms.json"
    path.write_text(json.dumps(transforms(views, camera, extra=extra), indent=2))
    return path
