"""Writing and reading coloured point clouds as binary little-endian PLY (x, y, z float32; red, green, blue uchar)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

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


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertices of a PLY point cloud: points ``float32 [N, 3]`` and colours ``uint8 [N, 3]`` or None.

    Supports ``binary_little_endian`` and ``ascii`` files whose vertex element has scalar properties (faces and
    other elements after the vertices are ignored). Raises ``ViewerError`` for anything else.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ViewerError(f"cannot read {path}: {e.strerror}") from e
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ViewerError(f"{path} is not a PLY file (no 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, n, props, in_vertex = None, 0, [], False
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                n = int(parts[2])
            elif n and not props:
                raise ViewerError(f"{path}: the vertex element must come first")
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise ViewerError(f"{path}: unsupported vertex property {' '.join(parts[1:])}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names):
        raise ViewerError(f"{path}: vertices have no x, y, z properties")
    if fmt == "binary_little_endian":
        dt = np.dtype([(name, "<" + t) for name, t in props])
        if len(raw) - body_start < n * dt.itemsize:
            raise ViewerError(f"{path} is truncated: {n} vertices need {n * dt.itemsize} bytes")
        v = np.frombuffer(raw, dt, count=n, offset=body_start)
        cols = {name: v[name] for name in names}
    elif fmt == "ascii":
        rows = raw[body_start:].decode("ascii").split("\n")[:n]
        table = np.array([r.split()[: len(names)] for r in rows], dtype=np.float64).reshape(-1, len(names))
        if len(table) < n:
            raise ViewerError(f"{path} is truncated: expected {n} vertices, found {len(table)}")
        cols = {name: table[:, i] for i, name in enumerate(names)}
    else:
        raise ViewerError(f"{path}: unsupported PLY format {fmt!r} (use binary_little_endian or ascii)")
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
    rgb = None
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([cols["red"], cols["green"], cols["blue"]], axis=1).astype(np.uint8)
    return pts, rgb
