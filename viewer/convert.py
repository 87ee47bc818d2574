"""Pure conversions from the project's conventions to what the viser scene takes.

Poses are Sim(3) ``[8]`` arrays ``[tx, ty, tz, qx, qy, qz, qw, s]`` (``T_world_cam``: camera coordinates into the
world, ``T·p = s·R·p + t``). viser places a node with a quaternion ``wxyz`` (scalar first) and a ``position``, both
parent-from-local, and a point cloud carries its own uniform ``scale``; so a keyframe cloud kept in its camera frame
is placed exactly by ``(wxyz, position, scale) = (q_wxyz, t, s)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewer.errors import ViewerError


@dataclass(frozen=True)
class NodePose:
    """A Sim(3) pose split the way viser places a node: ``p_world = scale · R(wxyz) · p_local + position``."""

    wxyz: np.ndarray
    """Unit quaternion, scalar first, float64 ``[4]``."""
    position: np.ndarray
    """Translation in world units, float64 ``[3]``."""
    scale: float
    """Uniform scale (> 0)."""


def node_pose(T_world_cam: np.ndarray) -> NodePose:
    """Split a Sim(3) ``[8]`` pose ``[t, q_xyzw, s]`` into viser's ``(wxyz, position, scale)``.

    The quaternion is normalised. Raises ``ViewerError`` on a wrong shape, non-finite values, a zero quaternion or
    a non-positive scale.
    """
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1)
    if T.shape != (8,):
        raise ViewerError(f"a pose must be a Sim(3) [8] array [tx,ty,tz,qx,qy,qz,qw,s], got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ViewerError(f"pose has non-finite values: {T.tolist()}")
    q = T[3:7]
    n = float(np.linalg.norm(q))
    if n < 1e-9:
        raise ViewerError("pose quaternion is zero; expected a unit quaternion [qx,qy,qz,qw]")
    if T[7] <= 0:
        raise ViewerError(f"pose scale must be > 0, got {T[7]}")
    q = q / n
    return NodePose(wxyz=np.array([q[3], q[0], q[1], q[2]]), position=T[:3].copy(), scale=float(T[7]))


def pose_from_matrix(T_world_cam: np.ndarray) -> np.ndarray:
    """Sim(3) ``[8]`` pose from a ``[4, 4]`` similarity matrix ``[[s·R, t], [0, 1]]`` (float64)."""
    M = np.asarray(T_world_cam, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ViewerError(f"expected a finite [4, 4] pose matrix, got shape {M.shape}")
    sR = M[:3, :3]
    s = float(np.cbrt(np.linalg.det(sR)))
    if s <= 0:
        raise ViewerError("pose matrix has a non-positive determinant; it is not a rotation times a scale")
    R = sR / s
    # Rotation matrix to quaternion (Shepperd's method, branch on the largest diagonal term).
    tr = np.trace(R)
    if tr > 0:
        w = np.sqrt(1.0 + tr) / 2
        x, y, z = (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        v = np.zeros(3)
        v[i] = np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 0.0)) / 2
        v[j] = (R[j, i] + R[i, j]) / (4 * v[i])
        v[k] = (R[k, i] + R[i, k]) / (4 * v[i])
        w = (R[k, j] - R[j, k]) / (4 * v[i])
        x, y, z = v
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return np.concatenate([M[:3, 3], q, [s]])


def rotation_matrix(wxyz: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation of a unit quaternion given scalar first."""
    w, x, y, z = (float(c) for c in wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def transform_points(T_world_cam: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Apply a Sim(3) ``[8]`` pose to points ``[N, 3]`` in the camera frame: world points ``[N, 3]`` float32."""
    p = node_pose(T_world_cam)
    R = rotation_matrix(p.wxyz)
    return (p.scale * (np.asarray(points_cam, dtype=np.float64) @ R.T) + p.position).astype(np.float32)


def vertical_fov(*, fy: float, height: int) -> float:
    """Vertical field of view in radians of a pinhole camera with focal ``fy`` pixels over ``height`` rows."""
    if fy <= 0 or height <= 0:
        raise ViewerError(f"fy and height must be positive, got fy={fy}, height={height}")
    return float(2.0 * np.arctan2(height / 2.0, fy))


def resize_longest(image: np.ndarray, side: int) -> np.ndarray:
    """Shrink an RGB ``uint8 [H, W, 3]`` image so its longest side is at most ``side`` pixels (never enlarges)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ViewerError(f"expected an RGB uint8 [H, W, 3] image, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    f = side / max(h, w)
    if f >= 1.0:
        return np.ascontiguousarray(img)
    size = (max(1, round(w * f)), max(1, round(h * f)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def confidence_colours(conf: np.ndarray) -> np.ndarray:
    """Colours ``uint8 [N, 3]`` for confidences ``[N]``: dark blue (low) to yellow (high).

    The ramp spans the 2nd to 98th percentile of ``log(conf)`` of the given points, so it adapts to the range of
    one keyframe (MASt3R confidences are ``>= 1`` and long-tailed).
    """
    c = np.log(np.maximum(np.asarray(conf, dtype=np.float64).reshape(-1), 1e-6))
    if c.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(c, [2.0, 98.0])
    t = np.clip((c - lo) / max(hi - lo, 1e-9), 0.0, 1.0)[:, None]
    low = np.array([30.0, 40.0, 130.0])
    mid = np.array([30.0, 160.0, 140.0])
    high = np.array([250.0, 230.0, 40.0])
    rgb = np.where(t < 0.5, low + (mid - low) * (t / 0.5), mid + (high - mid) * ((t - 0.5) / 0.5))
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """Segments ``[N-1, 2, 3]`` joining consecutive points ``[N, 3]`` (empty ``[0, 2, 3]`` for fewer than 2)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros((0, 2, 3), np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)
