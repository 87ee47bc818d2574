"""Write a rendered sequence to disk in the TUM RGB-D layout, plus an mp4 and a ground-truth point cloud.

Layout of ``out``::

    rgb/<t>.png  depth/<t>.png        colour, and depth as uint16 PNG with 5000 units per metre (TUM convention)
    rgb.txt  depth.txt                 "timestamp path" lines (timestamps = frame / fps, seconds, 6 decimals)
    groundtruth.txt                    TUM trajectory, T_world_cam
    calibration.yaml                   fx, fy, cx, cy, distortion [], width, height
    video.mp4                          the same frames (mp4v), fps as given
    gt.ply                             points of every frame's depth, back-projected to the world, voxel-filtered
    scene.yaml                         seed, family, frame count, image size (provenance)

The layout is read back by :class:`frontend.sources.tum.TumSource` (depth, poses and intrinsics included).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from evaluation.ply import write_ply
from evaluation.tum_io import write_tum
from frontend.sources.calibration import save_calibration
from geometry.camera import Intrinsics

TUM_DEPTH_SCALE = 5000.0
"""Depth PNG units per metre."""


@dataclass(frozen=True)
class WriteOptions:
    """What :class:`SequenceWriter` writes besides the TUM layout."""

    video: bool = True
    """Also write ``video.mp4``."""
    point_cloud: bool = True
    """Also write ``gt.ply``."""
    voxel: float = 0.02
    """Voxel size of the ``gt.ply`` filter, metres."""
    cloud_stride: int | None = None
    """Back-project every ``cloud_stride``-th pixel in each direction for ``gt.ply`` (None: ``max(1, W // 112)``)."""


def voxel_filter(points: np.ndarray, colors: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep one point (the first) per ``voxel``-sized cube."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, idx = np.unique(flat, return_index=True)
    idx.sort()
    return points[idx], colors[idx]


class SequenceWriter:
    """Streams frames into ``out`` (see the module docstring); call :meth:`close` (or use ``with``) to finish."""

    def __init__(self, out: str | Path, *, intrinsics: Intrinsics, fps: float = 30.0,
                 options: WriteOptions | None = None, meta: dict | None = None) -> None:
        self.out = Path(out)
        self.intrinsics = intrinsics
        self.fps = float(fps)
        self.options = options or WriteOptions()
        self.meta = dict(meta or {})
        (self.out / "rgb").mkdir(parents=True, exist_ok=True)
        (self.out / "depth").mkdir(exist_ok=True)
        self._ts: list[float] = []
        self._poses: list[np.ndarray] = []
        self._clouds: list[tuple[np.ndarray, np.ndarray]] = []
        self._video = None
        # image encoding runs on one background thread (OpenCV releases the GIL), in frame order
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="synth-writer")
        self._pending: list[Future] = []
        if self.options.video:
            self._video = cv2.VideoWriter(str(self.out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                          (intrinsics.width, intrinsics.height))
            if not self._video.isOpened():
                raise OSError(f"cannot write {self.out / 'video.mp4'} (OpenCV mp4v encoder unavailable)")
        s = self.options.cloud_stride or max(1, intrinsics.width // 112)
        self._stride = s
        v, u = np.mgrid[0:intrinsics.height:s, 0:intrinsics.width:s]
        self._rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                               np.ones_like(u, dtype=np.float64)], -1)

    def add(self, rgb: np.ndarray, depth: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Append one frame: ``rgb uint8 [H, W, 3]``, ``depth float32 [H, W]`` metres, ``T_world_cam [4, 4]``."""
        i = len(self._ts)
        t = i / self.fps
        name = f"{t:.6f}.png"
        bgr = np.ascontiguousarray(rgb[:, :, ::-1])
        d16 = np.clip(np.round(depth * TUM_DEPTH_SCALE), 0, 65535).astype(np.uint16)
        still = []
        for f in self._pending:
            if f.done():
                f.result()  # re-raise a write error as soon as it is known
            else:
                still.append(f)
        while len(still) > 64:  # bound the memory held by queued frames
            still.pop(0).result()
        self._pending = still
        self._pending.append(self._pool.submit(self._write_frame, name, bgr, d16))
        self._ts.append(t)
        self._poses.append(np.asarray(T_world_cam, dtype=np.float64))
        if self.options.point_cloud:
            s = self._stride
            d = depth[::s, ::s].astype(np.float64)
            ok = d > 0
            pc = self._rays[ok] * d[ok][:, None]
            T = self._poses[-1]
            self._clouds.append((pc @ T[:3, :3].T + T[:3, 3], rgb[::s, ::s][ok]))
            if len(self._clouds) >= 32:  # keep memory bounded: filter as we go
                self._clouds = [self._filtered_cloud()]

    def _write_frame(self, name: str, bgr: np.ndarray, d16: np.ndarray) -> None:
        if not cv2.imwrite(str(self.out / "rgb" / name), bgr):
            raise OSError(f"cannot write {self.out / 'rgb' / name}")
        if not cv2.imwrite(str(self.out / "depth" / name), d16):
            raise OSError(f"cannot write {self.out / 'depth' / name}")
        if self._video is not None:
            self._video.write(bgr)

    def close(self) -> None:
        """Wait for the frame files, write the text files and the point cloud, and finish the video."""
        self._pool.shutdown(wait=True)
        for f in self._pending:
            f.result()  # re-raise a write error here
        self._pending = []
        if self._video is not None:
            self._video.release()
            self._video = None
        names = [f"{t:.6f}" for t in self._ts]
        (self.out / "rgb.txt").write_text("# color images\n# timestamp filename\n"
                                          + "".join(f"{n} rgb/{n}.png\n" for n in names))
        (self.out / "depth.txt").write_text("# depth maps (uint16, 5000 per metre)\n# timestamp filename\n"
                                            + "".join(f"{n} depth/{n}.png\n" for n in names))
        if self._poses:
            write_tum(self.out / "groundtruth.txt", np.asarray(self._ts), np.stack(self._poses),
                      header="ground truth trajectory (T_world_cam)\ntimestamp tx ty tz qx qy qz qw")
        save_calibration(self.out / "calibration.yaml", self.intrinsics)
        if self.options.point_cloud and self._clouds:
            write_ply(self.out / "gt.ply", *self._filtered_cloud())
        meta = {**self.meta, "frames": len(self._ts), "fps": self.fps, "width": self.intrinsics.width,
                "height": self.intrinsics.height}
        (self.out / "scene.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))

    def _filtered_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        pts = np.concatenate([p for p, _ in self._clouds])
        cols = np.concatenate([c for _, c in self._clouds])
        return voxel_filter(pts, cols, self.options.voxel)

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
