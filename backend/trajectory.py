"""Poses for every frame, not only keyframes: ``T_world_cam = T_world_kf · T_kf_cam``.

Each tracked frame keeps its Sim(3) pose relative to the keyframe it was tracked against, so the all-frame trajectory
follows the keyframes wherever the backend moves them. Frames without a keyframe (processed while lost) are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from backend.errors import BackendError
from geometry import sim3


def all_frame_poses(*, kf_poses: torch.Tensor, kf_index: torch.Tensor, T_kf_cam: torch.Tensor) -> torch.Tensor:
    """``[F, 8]`` world poses of ``F`` frames from keyframe poses ``[K, 8]``, each frame's keyframe ``[F]`` (long,
    ``0 <= kf_index < K``) and relative poses ``T_kf_cam [F, 8]``."""
    if kf_poses.dim() != 2 or kf_poses.shape[1] != 8:
        raise BackendError(f"all_frame_poses: kf_poses must be [K, 8], got {tuple(kf_poses.shape)}")
    if T_kf_cam.shape != (kf_index.shape[0], 8):
        raise BackendError(f"all_frame_poses: T_kf_cam must be [F, 8] with F = {kf_index.shape[0]}, "
                           f"got {tuple(T_kf_cam.shape)}")
    if kf_index.numel() and (int(kf_index.min()) < 0 or int(kf_index.max()) >= kf_poses.shape[0]):
        raise BackendError(f"all_frame_poses: a keyframe index lies outside [0, {kf_poses.shape[0]})")
    return sim3.compose(kf_poses[kf_index.long()], T_kf_cam.to(kf_poses.dtype))


@dataclass
class FrameTrajectory:
    """Records ``(timestamp, keyframe, T_kf_cam)`` per frame and rebuilds the all-frame trajectory on demand."""

    frame_ids: list[int] = field(default_factory=list)
    """Frame indices, in arrival order."""
    timestamps: list[float] = field(default_factory=list)
    """Their timestamps, seconds."""
    kf_index: list[int] = field(default_factory=list)
    """Keyframe of each frame."""
    rel: list[torch.Tensor] = field(default_factory=list)
    """``float64 [8]`` pose of each frame relative to its keyframe."""

    def add(self, *, frame_id: int, timestamp: float, kf_index: int, T_kf_cam: torch.Tensor) -> None:
        """Record one tracked frame (``kf_index < 0``: lost, ignored)."""
        if kf_index < 0:
            return
        if self.frame_ids and frame_id == self.frame_ids[-1]:
            self.kf_index[-1], self.rel[-1] = int(kf_index), T_kf_cam.to(torch.float64).reshape(8).clone()
            return
        self.frame_ids.append(int(frame_id))
        self.timestamps.append(float(timestamp))
        self.kf_index.append(int(kf_index))
        self.rel.append(T_kf_cam.to(torch.float64).reshape(8).clone())

    def __len__(self) -> int:
        return len(self.frame_ids)

    def poses(self, kf_poses: torch.Tensor) -> torch.Tensor:
        """``[F, 8]`` world poses under the current keyframe poses ``[K, 8]``."""
        if not self.frame_ids:
            return sim3.identity(0, dtype=torch.float64)
        return all_frame_poses(kf_poses=kf_poses.to(torch.float64), kf_index=torch.tensor(self.kf_index),
                               T_kf_cam=torch.stack(self.rel))

    def tum_lines(self, kf_poses: torch.Tensor) -> list[str]:
        """TUM trajectory lines ``timestamp tx ty tz qx qy qz qw`` (scale dropped, as MASt3R-SLAM writes them)."""
        T = self.poses(kf_poses)
        return [f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in row[:7].tolist())
                for ts, row in zip(self.timestamps, T, strict=True)]
