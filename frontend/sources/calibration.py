"""Calibration YAML files that override a source's intrinsics.

Two layouts are accepted::

    fx: 535.4            # or, MASt3R-SLAM style:
    fy: 539.2            #   width: 640
    cx: 320.1            #   height: 480
    cy: 247.6            #   calibration: [fx, fy, cx, cy, k1, k2, p1, p2, k3]
    distortion: [0.26, -0.95, -0.005, 0.003, 1.16]   # optional, OpenCV order
    width: 640           # optional: the size the values refer to (default: the images' size)
    height: 480

Values are pixels with integer pixel centres (OpenCV). The file is parsed with ``yaml.safe_load`` only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from frontend.sources.base import SourceError
from geometry.camera import Intrinsics


@dataclass(frozen=True)
class Calibration:
    """Intrinsics read from a calibration file, possibly without an image size."""

    fx: float
    """Focal length along u, pixels."""
    fy: float
    """Focal length along v, pixels."""
    cx: float
    """Principal point u, pixels."""
    cy: float
    """Principal point v, pixels."""
    distortion: tuple[float, ...] = ()
    """OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...])."""
    width: int | None = None
    """Image width the values refer to; ``None``: whatever size the images have."""
    height: int | None = None
    """Image height the values refer to; ``None``: whatever size the images have."""

    def intrinsics(self, *, width: int, height: int, source: str = "calibration") -> Intrinsics:
        """The intrinsics for images of ``width x height`` (the file's own size if it states one)."""
        w = self.width if self.width is not None else width
        h = self.height if self.height is not None else height
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, int(w), int(h), self.distortion)


def _number(d: dict, key: str, path: Path) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise SourceError(f"{path}: '{key}' must be a number, got {v!r}")
    return float(v)


def parse_calibration(data: object, *, path: Path) -> Calibration:
    """Build a :class:`Calibration` from the parsed YAML ``data`` (a mapping); raise :class:`SourceError`."""
    if not isinstance(data, dict):
        raise SourceError(f"{path}: expected a mapping with fx, fy, cx, cy (or width, height, calibration)")
    if "calibration" in data:
        vals = data["calibration"]
        if not isinstance(vals, list) or len(vals) < 4 or not all(isinstance(v, int | float) for v in vals):
            raise SourceError(f"{path}: 'calibration' must be a list [fx, fy, cx, cy, distortion...] of numbers")
        fx, fy, cx, cy = (float(v) for v in vals[:4])
        dist = tuple(float(v) for v in vals[4:])
    else:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise SourceError(f"{path}: missing {', '.join(missing)}; a calibration file needs fx, fy, cx, cy")
        fx, fy, cx, cy = (_number(data, k, path) for k in ("fx", "fy", "cx", "cy"))
        d = data.get("distortion", [])
        if d is None:
            d = []
        if not isinstance(d, list) or not all(isinstance(v, int | float) for v in d):
            raise SourceError(f"{path}: 'distortion' must be a list of numbers (k1, k2, p1, p2[, k3])")
        dist = tuple(float(v) for v in d)
    if len(dist) not in (0, 4, 5, 8, 12, 14):
        raise SourceError(f"{path}: {len(dist)} distortion coefficients; OpenCV takes 4, 5, 8, 12 or 14")
    if fx <= 0 or fy <= 0:
        raise SourceError(f"{path}: focal lengths must be positive, got fx={fx}, fy={fy}")
    w, h = data.get("width"), data.get("height")
    if (w is None) != (h is None):
        raise SourceError(f"{path}: give both width and height, or neither")
    if w is not None and (not isinstance(w, int) or not isinstance(h, int) or w <= 0 or h <= 0):
        raise SourceError(f"{path}: width and height must be positive integers, got {w!r}, {h!r}")
    return Calibration(fx, fy, cx, cy, dist, w, h)


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration YAML file (see the module docstring); raise :class:`SourceError` on a bad file."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(f"calibration file {path} does not exist")
    try:
        text = path.read_text()
        if text.startswith("%YAML"):
            text = text.split("\n", 1)[1] if "\n" in text else ""
        data = yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise SourceError(f"{path}: cannot parse the calibration YAML ({e.__class__.__name__}: {e})") from None
    return parse_calibration(data, path=path)


def save_calibration(path: str | Path, intrinsics: Intrinsics) -> None:
    """Write ``intrinsics`` as a calibration YAML file (the fx/fy/cx/cy layout, with width and height)."""
    data = {"fx": float(intrinsics.fx), "fy": float(intrinsics.fy), "cx": float(intrinsics.cx),
            "cy": float(intrinsics.cy), "distortion": [float(d) for d in intrinsics.distortion],
            "width": int(intrinsics.width), "height": int(intrinsics.height)}
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False))
