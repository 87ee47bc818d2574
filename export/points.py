"""The exported points: the run's map (every keyframe's confident pixels in the world), voxel-downsampled.

Each exported point is one keyframe pixel: it lies on that pixel's ray of the exported camera at the depth ``z`` of
the keyframe's pointmap, moved into the world with the keyframe's Sim(3) pose (for calibrated runs the pointmap
already lies on those rays; for estimated intrinsics this places it where the exported camera sees it). So every
point reprojects exactly onto the pixel its track names. Downsampling keeps, in every occupied voxel of a regular
grid, the most confident point; the voxel edge is the smallest (found by bisection) that leaves at most
``max_points`` points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from export.errors import ExportError
from export.run_folder import Keyframe
from export.views import Pinhole
from geometry import sim3
from geometry.host import to_numpy


@dataclass
class MapPoints:
    """Points with their origin pixel."""

    xyz: np.ndarray
    """``float64 [N, 3]`` world frame."""
    rgb: np.ndarray
    """``uint8 [N, 3]`` colours (the keyframe image at the pixel)."""
    kf_row: np.ndarray
    """``int64 [N]`` row of the point's keyframe in the run's keyframe list."""
    u: np.ndarray
    """``int64 [N]`` working-image column of the pixel."""
    v: np.ndarray
    """``int64 [N]`` working-image row of the pixel."""
    conf: np.ndarray
    """``float32 [N]`` confidence."""
    voxel: float = 0.0
    """The voxel edge used (world units; 0 = not downsampled)."""

    def __len__(self) -> int:
        return len(self.xyz)

    def take(self, idx: np.ndarray, *, voxel: float) -> MapPoints:
        """The points at ``idx``."""
        return MapPoints(self.xyz[idx], self.rgb[idx], self.kf_row[idx], self.u[idx], self.v[idx], self.conf[idx],
                         voxel)


def keyframe_points(keyframes: list[Keyframe], camera: Pinhole, *, conf_threshold: float) -> MapPoints:
    """Every keyframe pixel with ``conf > conf_threshold`` and a point in front of the camera, placed on the ray of
    ``camera`` (the working camera, corner convention) at the pointmap's depth, in the world frame."""
    xyz, rgb, rows, us, vs, cs = [], [], [], [], [], []
    for row, kf in enumerate(keyframes):
        H, W = kf.conf.shape
        z = kf.pointmap[..., 2].astype(np.float64)
        ok = (kf.conf > conf_threshold) & np.isfinite(kf.pointmap).all(-1) & (z > 0)
        v, u = np.nonzero(ok)
        zz = z[v, u]
        p = np.stack([(u + 0.5 - camera.cx) / camera.fx * zz, (v + 0.5 - camera.cy) / camera.fy * zz, zz], 1)
        world = to_numpy(sim3.act(torch.from_numpy(kf.T_world_cam), torch.from_numpy(p)))
        xyz.append(world)
        rgb.append(kf.rgb[v, u])
        rows.append(np.full(len(u), row, np.int64))
        us.append(u.astype(np.int64))
        vs.append(v.astype(np.int64))
        cs.append(kf.conf[v, u].astype(np.float32))
    pts = MapPoints(np.concatenate(xyz), np.concatenate(rgb), np.concatenate(rows), np.concatenate(us),
                    np.concatenate(vs), np.concatenate(cs))
    if len(pts) == 0:
        raise ExportError(f"the run's keyframes have no point with confidence above {conf_threshold}: nothing to "
                          "export")
    return pts


def _voxel_keys(xyz: np.ndarray, voxel: float) -> np.ndarray:
    ijk = np.floor((xyz - xyz.min(0)) / voxel).astype(np.int64)
    n = ijk.max(0) + 1
    return (ijk[:, 0] * n[1] + ijk[:, 1]) * n[2] + ijk[:, 2]


def voxel_downsample(points: MapPoints, *, max_points: int) -> MapPoints:
    """At most ``max_points`` points: the most confident one of every occupied voxel, for the smallest voxel edge
    that leaves no more than ``max_points`` (bisection on a log scale). All points when they are few enough."""
    if max_points < 1:
        raise ExportError(f"--max-points must be at least 1, got {max_points}")
    if len(points) <= max_points:
        return points
    order = np.argsort(-points.conf, kind="stable")  # the first of a voxel in this order is its most confident
    xyz = points.xyz[order]
    extent = float((xyz.max(0) - xyz.min(0)).max())
    if extent <= 0:
        return points.take(order[:max_points], voxel=0.0)

    def count(pts: np.ndarray, voxel: float) -> int:
        return len(np.unique(_voxel_keys(pts, voxel)))

    # bisect the edge on at most 10 points per wanted voxel (a voxel that holds many points is occupied in a
    # sample too), then check it on every point and widen it until the cap holds
    step = max(1, len(xyz) // (10 * max_points))
    sample = xyz[::step]
    lo, hi = extent * 1e-6, extent * 2.0  # counts: many at lo, one at hi
    for _ in range(60):
        mid = float(np.sqrt(lo * hi))
        if count(sample, mid) <= max_points:
            hi = mid
        else:
            lo = mid
        if hi / lo < 1.001:
            break
    voxel = hi
    while True:
        _, first = np.unique(_voxel_keys(xyz, voxel), return_index=True)
        if len(first) <= max_points:
            return points.take(order[np.sort(first)], voxel=voxel)
        voxel *= 1.02
