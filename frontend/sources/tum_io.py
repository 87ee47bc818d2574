"""TUM trajectory text files: ``timestamp tx ty tz qx qy qz qw`` per line, ``T_world_cam``, ``#`` comments.

Readers and writers here are plain file I/O (no maths beyond quaternion <-> matrix conversion). Timestamps are
written with 6 decimals (microseconds), enough for TUM and EuRoC (in seconds) and for frame numbers.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


class TrajectoryFileError(ValueError):
    """A trajectory file is missing or malformed; the message names the file and line."""


def read_tum(path: str | Path, *, what: str = "trajectory") -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file: returns ``(timestamps [N] float64, poses [N, 7] float64 = tx ty tz qx qy qz qw)``.

    Blank lines and ``#`` comments are ignored; commas are accepted as separators. Raises
    :class:`TrajectoryFileError` for a missing file, a malformed line, a non-finite value, a zero quaternion or an
    empty file.
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryFileError(f"{what} file {path} does not exist")
    ts: list[float] = []
    rows: list[list[float]] = []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryFileError(f"{what} file {path} cannot be read: {e}") from None
    for n, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise TrajectoryFileError(f"{path}:{n}: expected 8 values 'timestamp tx ty tz qx qy qz qw', "
                                      f"got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise TrajectoryFileError(f"{path}:{n}: not a number in {s!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise TrajectoryFileError(f"{path}:{n}: non-finite value in {s!r}")
        if math.sqrt(sum(v * v for v in vals[4:])) < 1e-9:
            raise TrajectoryFileError(f"{path}:{n}: zero quaternion")
        ts.append(vals[0])
        rows.append(vals[1:])
    if not ts:
        raise TrajectoryFileError(f"{what} file {path} has no poses")
    return np.asarray(ts, dtype=np.float64), np.asarray(rows, dtype=np.float64)


def poses_to_matrices(poses: np.ndarray) -> np.ndarray:
    """``[N, 7]`` (t, q_xyzw) -> ``[N, 4, 4]`` float64 rigid transforms (quaternions normalised)."""
    poses = np.asarray(poses, dtype=np.float64)
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    if len(poses):
        T[:, :3, :3] = Rotation.from_quat(poses[:, 3:7]).as_matrix()
        T[:, :3, 3] = poses[:, :3]
    return T


def matrices_to_poses(T: np.ndarray) -> np.ndarray:
    """``[N, 4, 4]`` rigid (or similarity: the scale is divided out of the rotation) -> ``[N, 7]`` (t, q_xyzw)."""
    T = np.asarray(T, dtype=np.float64)
    A = T[:, :3, :3]
    s = np.cbrt(np.linalg.det(A))
    if np.any(s <= 0):
        raise ValueError("matrices_to_poses: a transform has a non-positive determinant")
    R = A / s[:, None, None]
    q = Rotation.from_matrix(R).as_quat()
    return np.concatenate([T[:, :3, 3], q], axis=1)


def read_tum_matrices(path: str | Path, *, what: str = "trajectory") -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`read_tum` but returns ``(timestamps [N], T_world_cam [N, 4, 4])``."""
    ts, poses = read_tum(path, what=what)
    return ts, poses_to_matrices(poses)


def write_tum(path: str | Path, timestamps: np.ndarray, poses: np.ndarray, *, header: str | None = None) -> None:
    """Write a TUM file. ``poses``: ``[N, 7]`` (t, q_xyzw), ``[N, 8]`` Sim(3) (scale dropped) or ``[N, 4, 4]``."""
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 3:
        poses = matrices_to_poses(poses)
    elif poses.ndim == 2 and poses.shape[1] == 8:
        poses = poses[:, :7]
    if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) != len(timestamps):
        raise ValueError(f"write_tum: need {len(timestamps)} poses of 7/8 values or 4x4, got {poses.shape}")
    lines = [] if header is None else [f"# {h}" for h in header.splitlines()]
    for t, p in zip(timestamps, poses, strict=True):
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in p))
    Path(path).write_text("\n".join(lines) + "\n")
