"""Writing and reading coloured point clouds as binary little-endian PLY (x, y, z float32; red, green, blue uchar)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluation.ply import PlyError
from evaluation.ply import read_ply as _read_ply
from viewer.errors import ViewerError

_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def ply_bytes(points: np.ndarray, colours: np.ndarray) -> bytes:
    """Encode points ``[N, 3]`` (any float, stored float32) and colours ``uint8 [N, 3]`` as a binary PLY file."""
    p = np.asarray(points)
    c = np.asarray(colours)
    if p.ndim != 2 or p.shape[1] != 3 or c.shape != p.shape or c.dtype != np.uint8:
        raise ViewerError(f"expected points [N, 3] and uint8 colours [N, 3], got {p.shape} and {c.dtype} {c.shape}")
    v = np.empty(len(p), _VERTEX)
    v["x"], v["y"], v["z"] = p[:, 0], p[:, 1], p[:, 2]
    v["red"], v["green"], v["blue"] = c[:, 0], c[:, 1], c[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment online3r map\n"
        f"element vertex {len(p)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    return header.encode("ascii") + v.tobytes()


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertices of a PLY point cloud: points ``float32 [N, 3]`` and colours ``uint8 [N, 3]`` or None.

    The project's one PLY reader (``evaluation.ply.read_ply``: ascii and binary, faces ignored), with float32
    points and ``ViewerError`` for a missing or malformed file.
    """
    try:
        pts, rgb = _read_ply(path)
    except PlyError as e:
        raise ViewerError(str(e)) from None
    return pts.astype(np.float32), rgb
