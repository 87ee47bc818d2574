"""Training pairs: two rendered views of one room with exact ground truth.

For a pair (view 1, view 2) with relative pose ``T_c1_c2`` (maps camera-2 coordinates into camera 1):

- ``pts1 [H, W, 3]``: view 1's points in camera 1 (metres); ``pts2 [H, W, 3]``: view 2's points **in camera 1**
  (what MASt3R's head 2 predicts); ``pts2_own``: view 2's points in camera 2 (for the swapped pass).
- ``corr [H*W]``: for every view-2 pixel ``n = u + W*v``, the linear index of the view-1 pixel that sees the same
  surface point (nearest pixel centre), or ``-1`` when it is outside view 1 or occluded there.

Camera 1 stands 0.8-2.0 m above the floor, pitched -25..+15 degrees, rolled +-5 degrees, yawed roughly towards
the room centre; camera 2 is moved by a baseline of up to ``max_baseline`` metres in a random direction and turned
by up to ``max_angle_deg`` about a random axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from training.render import PinholeCamera, render
from training.scenes import Scene, SceneConfig, sample_scene


@dataclass(frozen=True)
class PairConfig:
    """Image size and camera-motion ranges of training pairs."""

    width: int = 128
    """Image width, pixels (a multiple of the patch size 16)."""
    height: int = 96
    """Image height, pixels (a multiple of 16)."""
    focal: float = 100.0
    """Focal length, pixels (100 px at 128 wide is a 65-degree horizontal field of view)."""
    max_baseline: float = 0.3
    """Largest camera-2 offset, metres."""
    max_angle_deg: float = 15.0
    """Largest camera-2 rotation, degrees."""
    noise: float = 0.01
    """Pixel noise standard deviation (intensity in [0, 1])."""
    min_overlap: float = 0.3
    """Reject pairs where fewer view-2 pixels than this fraction have a valid correspondence."""
    pairs_per_scene: int = 4
    """Pairs drawn from every room before a new room is made (texture generation is amortised)."""

    def __post_init__(self) -> None:
        if self.width % 16 or self.height % 16 or self.width <= 0 or self.height <= 0:
            raise ValueError(f"pair size {self.width}x{self.height} must be positive multiples of 16")
        if self.max_baseline < 0 or not 0 <= self.max_angle_deg < 90:
            raise ValueError("max_baseline must be >= 0 and max_angle_deg in [0, 90)")

    def camera(self) -> PinholeCamera:
        """The pinhole camera of both views."""
        return PinholeCamera.centred(width=self.width, height=self.height, focal=self.focal)


@dataclass
class Pair:
    """Two views with ground truth (see the module docstring)."""

    rgb1: Tensor
    """``[H, W, 3]`` uint8."""
    rgb2: Tensor
    """``[H, W, 3]`` uint8."""
    depth1: Tensor
    """``[H, W]`` float32 camera-1 depth, metres."""
    depth2: Tensor
    """``[H, W]`` float32 camera-2 depth, metres."""
    T_c1_c2: Tensor
    """``[4, 4]`` float32 rigid transform from camera 2 into camera 1."""
    difficulty: float
    """``max(baseline / max_baseline, angle / max_angle)`` in [0, 1], for the curriculum."""


def axis_angle(axis: Tensor, angle: float | Tensor) -> Tensor:
    """``[3, 3]`` rotation by ``angle`` radians about the unit ``axis [3]`` (Rodrigues)."""
    a = axis / axis.norm().clamp(min=1e-12)
    k = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    angle = torch.as_tensor(angle, dtype=torch.float32)
    return torch.eye(3) + torch.sin(angle) * k + (1 - torch.cos(angle)) * (k @ k)


def look_rotation(yaw: float, pitch: float, roll: float) -> Tensor:
    """``R_world_cam [3, 3]`` for a camera yawed about world y (down), then pitched about its x, then rolled."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    base = torch.tensor([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])  # columns: right, down, forward
    return base @ axis_angle(torch.tensor([1.0, 0.0, 0.0]), pitch) @ axis_angle(torch.tensor([0.0, 0.0, 1.0]), roll)


def correspondences(depth1: Tensor, pts2_in1: Tensor, cam: PinholeCamera, *, rel_tol: float = 0.03) -> Tensor:
    """``[..., H*W]`` int64 view-1 pixel index of every view-2 pixel (``-1``: outside view 1 or occluded).

    Args:
        depth1: ``[..., H, W]`` camera-1 depth.
        pts2_in1: ``[..., H, W, 3]`` view-2 points in camera 1.
        cam: intrinsics of view 1.
        rel_tol: a projected point is visible in view 1 if its depth is within ``rel_tol`` (relative) of view 1's
            depth at the nearest pixel.
    """
    x, y, z = pts2_in1.unbind(-1)
    zs = z.clamp(min=1e-6)
    u = torch.round(cam.fx * x / zs + cam.cx)
    v = torch.round(cam.fy * y / zs + cam.cy)
    inside = (z > 1e-3) & (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
    idx = (v.clamp(0, cam.height - 1) * cam.width + u.clamp(0, cam.width - 1)).long()
    flat_d = depth1.flatten(-2)
    idx_f = idx.flatten(-2)
    d_at = flat_d.gather(-1, idx_f)
    visible = inside.flatten(-2) & ((d_at - z.flatten(-2)).abs() <= rel_tol * d_at)
    return torch.where(visible, idx_f, torch.full_like(idx_f, -1))


def pair_geometry(depth1: Tensor, depth2: Tensor, T_c1_c2: Tensor, cam: PinholeCamera) -> dict[str, Tensor]:
    """Ground-truth pointmaps and correspondences of (batched) pairs.

    Args:
        depth1, depth2: ``[..., H, W]`` depths, metres.
        T_c1_c2: ``[..., 4, 4]`` camera 2 -> camera 1.
        cam: intrinsics of both views.

    Returns:
        ``pts1``, ``pts2`` (view 2 in camera 1), ``pts2_own`` (view 2 in camera 2), each ``[..., H, W, 3]``,
        and ``corr [..., H*W]`` (see :func:`correspondences`).
    """
    rays = cam.rays().to(depth1)  # dtype and device of the depths
    pts1 = depth1[..., None] * rays
    pts2_own = depth2[..., None] * rays
    R = T_c1_c2[..., None, None, :3, :3]
    t = T_c1_c2[..., None, None, :3, 3]
    pts2 = (R @ pts2_own[..., None])[..., 0] + t
    return {"pts1": pts1, "pts2": pts2, "pts2_own": pts2_own,
            "corr": correspondences(depth1, pts2, cam)}


class PairSampler:
    """Draws :class:`Pair` s from random rooms, deterministic given the seed."""

    def __init__(self, scene_cfg: SceneConfig, pair_cfg: PairConfig, *, seed: int) -> None:
        self.scene_cfg = scene_cfg
        self.cfg = pair_cfg
        self.cam = pair_cfg.camera()
        self.gen = torch.Generator().manual_seed(seed)
        self._scene: Scene | None = None
        self._left = 0

    def _rand(self, lo: float, hi: float) -> float:
        return float(lo + (hi - lo) * torch.rand((), generator=self.gen))

    def _camera1(self, scene: Scene) -> Tensor | None:
        sx, height, sz = (float(v) for v in scene.size)
        c = torch.tensor([self._rand(0.5, sx - 0.5), -self._rand(0.8, min(2.0, height - 0.3)),
                          self._rand(0.5, sz - 0.5)])
        if bool(scene.inside_box(c, margin=0.3)):
            return None
        to_centre = math.atan2(sx / 2 - float(c[0]), sz / 2 - float(c[2]))
        yaw = to_centre + math.radians(self._rand(-60, 60))
        R = look_rotation(yaw, math.radians(self._rand(-25, 15)), math.radians(self._rand(-5, 5)))
        T = torch.eye(4)
        T[:3, :3], T[:3, 3] = R, c
        return T

    def _camera2(self, scene: Scene, T1: Tensor) -> tuple[Tensor, float] | None:
        direction = torch.randn(3, generator=self.gen)
        b = self._rand(0.0, self.cfg.max_baseline)
        ang = self._rand(0.0, self.cfg.max_angle_deg)
        c2 = T1[:3, 3] + b * direction / direction.norm()
        sx, height, sz = (float(v) for v in scene.size)
        if not (0.3 < c2[0] < sx - 0.3 and -height + 0.2 < c2[1] < -0.3 and 0.3 < c2[2] < sz - 0.3):
            return None
        if bool(scene.inside_box(c2, margin=0.3)):
            return None
        T2 = torch.eye(4)
        T2[:3, :3] = T1[:3, :3] @ axis_angle(torch.randn(3, generator=self.gen), math.radians(ang))
        T2[:3, 3] = c2
        diff = max(b / max(self.cfg.max_baseline, 1e-9), ang / max(self.cfg.max_angle_deg, 1e-9))
        return T2, diff

    def sample(self) -> Pair:
        """The next pair (retries camera draws until a valid, overlapping pair is found)."""
        for _ in range(200):
            if self._scene is None or self._left <= 0:
                self._scene = sample_scene(self.scene_cfg, self.gen)
                self._left = self.cfg.pairs_per_scene
            scene = self._scene
            T1 = self._camera1(scene)
            if T1 is None:
                continue
            cam2 = self._camera2(scene, T1)
            if cam2 is None:
                continue
            T2, diff = cam2
            rgb1, d1 = render(scene, self.cam, T1, noise=self.cfg.noise, gen=self.gen)
            rgb2, d2 = render(scene, self.cam, T2, noise=self.cfg.noise, gen=self.gen)
            if float(d1.min()) < 0.25 or float(d2.min()) < 0.25:
                continue
            T12 = torch.linalg.inv(T1.double()) @ T2.double()
            corr = pair_geometry(d1, d2, T12.float(), self.cam)["corr"]
            if float((corr >= 0).float().mean()) < self.cfg.min_overlap:
                continue
            self._left -= 1
            return Pair(rgb1=rgb1, rgb2=rgb2, depth1=d1, depth2=d2, T_c1_c2=T12.float(), difficulty=diff)
        raise RuntimeError("could not draw a valid pair in 200 tries; the room or motion ranges are degenerate")

    def sample_with_poses(self) -> tuple[Pair, Scene]:
        """Like :meth:`sample`, also returning the room the pair was drawn from."""
        pair = self.sample()
        assert self._scene is not None
        return pair, self._scene
