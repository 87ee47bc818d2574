"""A vectorised ray caster for :mod:`training.scenes` box rooms: exact depth, RGB with Lambertian shading.

Cameras follow OpenCV (x right, y down, z forward); ``T_world_cam [4, 4]`` maps camera coordinates into the
world frame of the scene. Depth is the z coordinate in the camera frame, metres. One ray per pixel through the
integer pixel centre ``(u, v)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from training.scenes import Scene, box_local, box_world

_EPS = 1e-4


@dataclass(frozen=True)
class PinholeCamera:
    """Ideal pinhole intrinsics of a ``width x height`` image (pixels)."""

    fx: float
    """Focal length along u, pixels."""
    fy: float
    """Focal length along v, pixels."""
    cx: float
    """Principal point u, pixels."""
    cy: float
    """Principal point v, pixels."""
    width: int
    """Image width, pixels."""
    height: int
    """Image height, pixels."""

    @classmethod
    def centred(cls, *, width: int, height: int, focal: float) -> PinholeCamera:
        """Square pixels, principal point at the image centre ``((W-1)/2, (H-1)/2)``."""
        return cls(focal, focal, (width - 1) / 2, (height - 1) / 2, width, height)

    def rays(self) -> Tensor:
        """``[H, W, 3]`` camera-frame ray directions with z = 1 (so ``depth * ray`` is the 3-D point)."""
        v, u = torch.meshgrid(torch.arange(self.height, dtype=torch.float32),
                              torch.arange(self.width, dtype=torch.float32), indexing="ij")
        return torch.stack(((u - self.cx) / self.fx, (v - self.cy) / self.fy, torch.ones_like(u)), dim=-1)


def _room_hit(o: Tensor, d: Tensor, size: Tensor) -> tuple[Tensor, Tensor]:
    """Exit distance ``[N]`` and surface id ``[N]`` of rays from ``o [3]`` inside the room along ``d [N, 3]``."""
    lo = torch.tensor([0.0, -float(size[1]), 0.0])
    hi = torch.tensor([float(size[0]), 0.0, float(size[2])])
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t_hi = (hi - o) / safe
    t_lo = (lo - o) / safe
    t_axis = torch.where(d > 0, t_hi, t_lo)
    t_axis = torch.where(d.abs() < 1e-12, torch.full_like(t_axis, float("inf")), t_axis)
    t, axis = t_axis.min(dim=-1)
    side = (d.gather(1, axis[:, None])[:, 0] > 0).long()
    return t, 2 * axis + side


def _box_hit(o: Tensor, d: Tensor, scene: Scene) -> tuple[Tensor, Tensor]:
    """Nearest entry distance ``[N]`` (inf if none) and surface id ``[N]`` of rays against all boxes."""
    n = d.shape[0]
    m = scene.n_boxes
    if m == 0:
        return torch.full((n,), float("inf")), torch.zeros(n, dtype=torch.long)
    ol = box_local((o - scene.box_center)[None], scene.box_yaw)[0]  # [M, 3]
    dl = box_local(d[:, None, :].expand(n, m, 3), scene.box_yaw)  # [N, M, 3]
    safe = torch.where(dl.abs() < 1e-12, torch.full_like(dl, 1e-12), dl)
    t1 = (-scene.box_half - ol) / safe
    t2 = (scene.box_half - ol) / safe
    tmin = torch.minimum(t1, t2)
    tmax = torch.maximum(t1, t2)
    t_near, axis = tmin.max(dim=-1)  # [N, M]
    t_far = tmax.min(dim=-1).values
    hit = (t_near < t_far) & (t_near > _EPS)
    t_near = torch.where(hit, t_near, torch.full_like(t_near, float("inf")))
    t, which = t_near.min(dim=-1)  # [N]
    axis = axis.gather(1, which[:, None])[:, 0]
    # the entry face faces the ray: side 0 (low face) when the local direction is positive
    dsel = dl[torch.arange(n), which].gather(1, axis[:, None])[:, 0]
    side = (dsel < 0).long()
    return t, 6 + 6 * which + 2 * axis + side


def _sample_texture(tex: Tensor, surf: Tensor, a: Tensor, b: Tensor, tiles: Tensor) -> Tensor:
    """Bilinear, wrapping lookup of ``tex [S, T, T, 3]`` at in-plane coordinates ``a, b [N]`` (metres)."""
    s, t = tex.shape[0], tex.shape[1]
    scale = t / tiles[surf]
    fu = a * scale
    fv = b * scale
    u0 = torch.floor(fu)
    v0 = torch.floor(fv)
    wu = (fu - u0)[:, None]
    wv = (fv - v0)[:, None]
    u0 = u0.long() % t
    v0 = v0.long() % t
    u1 = (u0 + 1) % t
    v1 = (v0 + 1) % t
    flat = tex.reshape(s * t * t, 3)
    base = surf * t * t

    def at(vv: Tensor, uu: Tensor) -> Tensor:
        return flat[base + vv * t + uu]

    return ((1 - wu) * (1 - wv) * at(v0, u0) + wu * (1 - wv) * at(v0, u1) + (1 - wu) * wv * at(v1, u0)
            + wu * wv * at(v1, u1))


def render(scene: Scene, cam: PinholeCamera, T_world_cam: Tensor, *, noise: float = 0.0,
           gen: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Render one view.

    Args:
        scene: the room.
        cam: intrinsics.
        T_world_cam: ``[4, 4]`` float camera-to-world pose; the camera centre must lie inside the room and
            outside every box.
        noise: standard deviation of additive Gaussian pixel noise (in [0, 1] intensity units).
        gen: generator for the noise.

    Returns:
        ``rgb`` uint8 ``[H, W, 3]`` and ``depth`` float32 ``[H, W]`` (metres, camera z, always > 0).
    """
    T = T_world_cam.to(torch.float32)
    R, o = T[:3, :3], T[:3, 3]
    rays_c = cam.rays().reshape(-1, 3)
    d = rays_c @ R.T  # world directions, with camera z = 1 scaling
    t_room, s_room = _room_hit(o, d, scene.size)
    t_box, s_box = _box_hit(o, d, scene)
    use_box = t_box < t_room
    t = torch.where(use_box, t_box, t_room)
    surf = torch.where(use_box, s_box, s_room)
    p = o + t[:, None] * d  # world hit points
    # in-plane coordinates and normals, in each surface's own frame
    n_pts = p.shape[0]
    axis = (surf % 6) // 2
    side = surf % 2
    box_id = (surf - 6).div(6, rounding_mode="floor").clamp(min=0)
    local = p.clone()
    if scene.n_boxes:
        loc_b = box_local((p - scene.box_center[box_id])[:, None, :], scene.box_yaw[box_id][:, None])[:, 0]
        local = torch.where(use_box[:, None], loc_b, p)
    other = torch.tensor([[1, 2], [0, 2], [0, 1]])[axis]  # [N, 2]
    a = local.gather(1, other[:, :1])[:, 0]
    b = local.gather(1, other[:, 1:])[:, 0]
    albedo = _sample_texture(scene.textures, surf, a, b, scene.tiles)
    normal_l = torch.zeros(n_pts, 3)
    sign = torch.where(use_box, side.float() * 2 - 1, 1 - side.float() * 2)  # room normals point inwards
    normal_l[torch.arange(n_pts), axis] = sign
    if scene.n_boxes:
        normal_w = box_world(normal_l[:, None, :], scene.box_yaw[box_id][:, None])[:, 0]
        normal = torch.where(use_box[:, None], normal_w, normal_l)
    else:
        normal = normal_l
    to_light = scene.light - p
    dist2 = (to_light * to_light).sum(-1).clamp(min=1e-6)
    lambert = ((normal * to_light).sum(-1) / dist2.sqrt()).clamp(min=0)
    shade = scene.ambient + (1 - scene.ambient) * lambert * (6.0 / (6.0 + dist2))
    img = albedo * shade[:, None]
    if noise > 0:
        img = img + noise * torch.randn(img.shape, generator=gen)
    rgb = (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).reshape(cam.height, cam.width, 3)
    depth = t.reshape(cam.height, cam.width)  # rays have camera z = 1, so t is the camera depth
    return rgb, depth.to(torch.float32)
