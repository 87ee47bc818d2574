"""EuRoC MAV reader: ``mav0/cam0/data.csv`` (``timestamp_ns,filename``), ``mav0/cam0/data/``, ``sensor.yaml``.

* Timestamps: the file's nanoseconds converted to **seconds** (float64, sub-microsecond resolution).
* Images are grayscale (delivered as 3-channel RGB) and always undistorted (radial-tangential model from
  ``sensor.yaml``; alpha 0, principal point centred), so the delivered intrinsics have no distortion.
* Ground truth (optional): ``mav0/state_groundtruth_estimate0/data.csv`` (body poses, quaternion ``w x y z``)
  composed with the camera extrinsics ``T_BS`` of ``sensor.yaml``, associated by nearest timestamp within 5 ms.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from frontend.sources.association import associate_nearest
from frontend.sources.base import FrameSource, RawFrame, SourceError, SourceOptions, sort_by_timestamp
from frontend.sources.imageio import read_rgb
from geometry.camera import Intrinsics

log = logging.getLogger(__name__)


def find_mav0(path: Path) -> Path | None:
    """The ``mav0`` folder of a EuRoC sequence given the sequence folder or ``mav0`` itself."""
    if path.name == "mav0" and (path / "cam0").is_dir():
        return path
    if (path / "mav0" / "cam0").is_dir():
        return path / "mav0"
    return None


def read_sensor_yaml(path: Path) -> tuple[Intrinsics, np.ndarray]:
    """Parse a EuRoC camera ``sensor.yaml``: (intrinsics with distortion, ``T_body_cam [4, 4]``)."""
    try:
        text = path.read_text()
        if text.startswith("%YAML"):
            text = text.split("\n", 1)[1]
        d = yaml.safe_load(text)
        fu, fv, cu, cv = (float(v) for v in d["intrinsics"])
        w, h = (int(v) for v in d["resolution"])
        dist = tuple(float(v) for v in d.get("distortion_coefficients", []) or [])
        model = d.get("distortion_model", "radial-tangential")
        T_bs = np.eye(4)
        if isinstance(d.get("T_BS"), dict) and "data" in d["T_BS"]:
            T_bs = np.asarray(d["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise SourceError(f"{path}: not a EuRoC camera sensor.yaml ({e.__class__.__name__}: {e})") from None
    if model not in ("radial-tangential", "radtan", "none"):
        raise SourceError(f"{path}: distortion model {model!r} is not supported (only radial-tangential)")
    return Intrinsics(fu, fv, cu, cv, w, h, dist), T_bs


def read_euroc_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Body poses of ``state_groundtruth_estimate0/data.csv``: ``(timestamps [N] s, T_world_body [N, 4, 4])``."""
    try:
        data = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except (OSError, ValueError) as e:
        raise SourceError(f"{path}: cannot parse the EuRoC ground truth ({e})") from None
    if data.shape[1] < 8 or len(data) == 0:
        raise SourceError(f"{path}: expected rows 'timestamp_ns, px, py, pz, qw, qx, qy, qz, ...'")
    T = np.tile(np.eye(4), (len(data), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(data[:, [5, 6, 7, 4]]).as_matrix()
    T[:, :3, 3] = data[:, 1:4]
    return data[:, 0] * 1e-9, T


class EurocSource(FrameSource):
    """The ``cam0`` stream of one EuRoC sequence (always undistorted)."""

    kind = "euroc"

    def __init__(self, path: Path, *, options: SourceOptions | None = None, camera: str = "cam0") -> None:
        options = replace(options or SourceOptions(), undistort=True)
        super().__init__(path, options=options)
        mav0 = find_mav0(self.path)
        if mav0 is None:
            raise SourceError(f"{self.path} is not a EuRoC sequence (no mav0/{camera} folder)")
        cam = mav0 / camera
        csv = cam / "data.csv"
        if not csv.is_file():
            raise SourceError(f"{csv} does not exist")
        ts, names = [], []
        for n, line in enumerate(csv.read_text().splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [p.strip() for p in s.split(",")]
            try:
                ts.append(int(parts[0]) * 1e-9)
                names.append(parts[1])
            except (ValueError, IndexError):
                log.warning("%s:%d: malformed line %r skipped", csv, n, s)
        if not ts:
            raise SourceError(f"{csv} lists no frames")
        self.timestamps, self.files = sort_by_timestamp(ts, names, what=str(csv))
        self.data_dir = cam / "data"
        sensor = cam / "sensor.yaml"
        T_bs = np.eye(4)
        if sensor.is_file():
            self.native_intrinsics, T_bs = read_sensor_yaml(sensor)
        self._gt: tuple[np.ndarray, np.ndarray] | None = None
        self.gt_poses: list[np.ndarray | None] = [None] * len(self.timestamps)
        gpath = mav0 / "state_groundtruth_estimate0" / "data.csv"
        if gpath.is_file():
            gts, T_wb = read_euroc_groundtruth(gpath)
            T_wc = T_wb @ T_bs
            self._gt = (gts, T_wc)
            idx = associate_nearest(np.asarray(self.timestamps), gts, max_diff=0.005)
            self.gt_poses = [T_wc[k] if k >= 0 else None for k in idx]

    def _entries(self) -> int:
        return len(self.files)

    def _read(self, i: int) -> RawFrame:
        return RawFrame(timestamp=self.timestamps[i], rgb=read_rgb(self.data_dir / self.files[i]),
                        T_world_cam=self.gt_poses[i], name=self.files[i])

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        return self._gt
