"""PLY point clouds: read ASCII or binary (little/big endian) vertex x, y, z (+ optional red, green, blue);
write binary little-endian float32 x, y, z + uint8 red, green, blue (the layout MASt3R-SLAM writes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


class PlyError(ValueError):
    """A PLY file is missing or malformed."""


def _records(points: np.ndarray, colors: np.ndarray | None) -> np.ndarray:
    """The binary vertex records of ``points [N, 3]`` (float32) and optional ``colors [N, 3]`` (uint8)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = np.asarray(colors).reshape(-1, 3)
        if len(colors) != len(pts):
            raise ValueError(f"write_ply: {len(pts)} points but {len(colors)} colours")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(pts), dtype=fields)
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        data["red"], data["green"], data["blue"] = (colors[:, k].astype(np.uint8) for k in range(3))
    return data


def _header(count: str, *, colors: bool) -> bytes:
    props = "".join(f"property float {n}\n" for n in "xyz")
    if colors:
        props += "".join(f"property uchar {n}\n" for n in ("red", "green", "blue"))
    return f"ply\nformat binary_little_endian 1.0\nelement vertex {count}\n{props}end_header\n".encode("ascii")


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write ``points [N, 3]`` (float32 on disk) and optional ``colors [N, 3]`` uint8 as a binary PLY."""
    data = _records(points, colors)
    with open(path, "wb") as f:
        f.write(_header(str(len(data)), colors=colors is not None))
        f.write(data.tobytes())


class PlyWriter:
    """A binary PLY written piece by piece (:meth:`add`), so that a large map is never held whole: the same records
    as :func:`write_ply`; the header's vertex count is written when the file is closed, zero-padded to a fixed width
    (``element vertex 000000000012345``, which every PLY reader parses as the number). Use as a context manager."""

    WIDTH = 15
    """Digits of the vertex count."""

    def __init__(self, path: str | Path, *, colors: bool = True) -> None:
        self.path = Path(path)
        self.colors = colors
        self.count = 0
        """Vertices written so far."""
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed by close()
        head = _header("0" * self.WIDTH, colors=colors)
        self._count_at = head.index(b"element vertex ") + len(b"element vertex ")
        self._f.write(head)

    def add(self, points: np.ndarray, colors: np.ndarray | None = None) -> None:
        """Append ``points [N, 3]`` (with ``colors [N, 3]`` uint8 when the file has colours)."""
        if (colors is None) == self.colors:
            raise ValueError("PlyWriter.add: colours must be given exactly when the file has them")
        data = _records(points, colors)
        self._f.write(data.tobytes())
        self.count += len(data)

    def close(self) -> None:
        """Write the vertex count into the header and close the file (idempotent)."""
        if self._f.closed:
            return
        if self.count >= 10**self.WIDTH:
            raise ValueError(f"PlyWriter: {self.count} vertices do not fit the header's {self.WIDTH} digits")
        self._f.seek(self._count_at)
        self._f.write(f"{self.count:0{self.WIDTH}d}".encode("ascii"))
        self._f.close()

    def __enter__(self) -> PlyWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertices of a PLY file: ``(points [N, 3] float64, colors [N, 3] uint8 or None)``.

    Other elements (faces) after the vertices are ignored. Raises :class:`PlyError`.
    """
    path = Path(path)
    if not path.is_file():
        raise PlyError(f"point cloud {path} does not exist")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyError(f"{path} is not a PLY file (no 'ply' magic / end_header)")
    nl = raw.find(b"\n", end)
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    body = raw[nl + 1:]
    fmt, n_vertex, props, in_vertex, before = None, None, [], False, 0
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                n_vertex = int(tok[2])
            elif n_vertex is None:
                before += 1
        elif tok[0] == "property" and in_vertex:
            if tok[1] == "list":
                raise PlyError(f"{path}: list properties on vertices are not supported")
            if tok[1] not in _PLY_TYPES:
                raise PlyError(f"{path}: unknown property type {tok[1]}")
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    if n_vertex is None or fmt is None:
        raise PlyError(f"{path}: no vertex element or format line")
    if before:
        raise PlyError(f"{path}: elements before 'vertex' are not supported")
    names = [p for p, _ in props]
    if not all(c in names for c in "xyz"):
        raise PlyError(f"{path}: vertices have no x, y, z properties")
    try:
        if fmt == "ascii":
            rows = body.decode("ascii").split("\n")
            rows = [r for r in rows if r.strip()][:n_vertex]
            table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64).reshape(-1, len(props))
            if len(table) != n_vertex:
                raise PlyError(f"{path}: header says {n_vertex} vertices, file has {len(table)}")
            get = {n: table[:, k] for k, n in enumerate(names)}
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            e = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(n, e + t) for n, t in props])
            if len(body) < dt.itemsize * n_vertex:
                raise PlyError(f"{path}: truncated ({len(body)} bytes for {n_vertex} vertices)")
            arr = np.frombuffer(body, dtype=dt, count=n_vertex)
            get = {n: arr[n] for n in names}
        else:
            raise PlyError(f"{path}: unknown PLY format {fmt}")
    except (ValueError, UnicodeDecodeError) as err:
        if isinstance(err, PlyError):
            raise
        raise PlyError(f"{path}: malformed vertex data ({err})") from None
    pts = np.stack([get["x"], get["y"], get["z"]], axis=1).astype(np.float64)
    cols = None
    if all(c in names for c in ("red", "green", "blue")):
        cols = np.stack([get["red"], get["green"], get["blue"]], axis=1).astype(np.uint8)
    return pts, cols
