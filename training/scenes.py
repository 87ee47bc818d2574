"""Procedural box rooms for training the demo network: geometry and tileable textures.

A private, compact scene family for fast on-CPU training-pair generation (the project's full synthetic-scene
library is ``synth/``; this module only needs box rooms that a ray caster in :mod:`training.render` can draw in a
few milliseconds).

World frame: metres, **y points down** (gravity +y), the floor is the plane ``y = 0`` and the ceiling
``y = -height``; the room spans ``x in [0, size_x]``, ``z in [0, size_z]``. Boxes rotate about the vertical axis.

Surfaces are numbered: the 6 room faces first (``2 * axis + side``, side 0 = the low-coordinate wall), then 6 per
box in the same order. Every surface owns one tileable texture ``[T, T, 3]`` (float in [0, 1]) repeated every
``tile`` metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

FAMILIES = ("train", "stripes", "lowtex")
"""Scene families: ``train`` (mixed textures, palette without purple/magenta hues), ``stripes`` (held-out:
stripes only, saturated purple/magenta palette), ``lowtex`` (held-out: nearly uniform surfaces)."""


@dataclass(frozen=True)
class SceneConfig:
    """Ranges of the procedural room family (sizes in metres)."""

    family: str = "train"
    """Texture family, one of :data:`FAMILIES`."""
    room_min: tuple[float, float, float] = (3.0, 2.4, 3.0)
    """Smallest room size (x, height, z)."""
    room_max: tuple[float, float, float] = (6.0, 3.4, 6.0)
    """Largest room size (x, height, z)."""
    boxes: tuple[int, int] = (3, 8)
    """Inclusive range of the number of boxes."""
    box_size: tuple[float, float] = (0.3, 1.2)
    """Range of a box's full side lengths."""
    float_prob: float = 0.3
    """Probability that a box floats instead of resting on the floor."""
    texture_size: int = 64
    """Texels per texture tile side (power of two)."""
    tile: tuple[float, float] = (0.6, 2.0)
    """Range of the tile size of a texture on its surface, in metres."""

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"scene family {self.family!r} is unknown; choose one of {FAMILIES}")
        if any(a > b for a, b in zip(self.room_min, self.room_max, strict=True)) or min(self.room_min) < 1.5:
            raise ValueError(f"room_min {self.room_min} must be >= 1.5 m and not above room_max {self.room_max}")
        if self.boxes[0] < 0 or self.boxes[0] > self.boxes[1]:
            raise ValueError(f"boxes range {self.boxes} must be 0 <= low <= high")
        if self.texture_size < 8 or self.texture_size & (self.texture_size - 1):
            raise ValueError(f"texture_size must be a power of two >= 8, got {self.texture_size}")


@dataclass
class Scene:
    """One room: geometry, textures and a point light (see the module docstring for frames)."""

    size: Tensor
    """``[3]`` room size (x, height, z) in metres."""
    box_center: Tensor
    """``[M, 3]`` box centres in the world frame."""
    box_half: Tensor
    """``[M, 3]`` box half sizes along the box's own axes."""
    box_yaw: Tensor
    """``[M]`` rotation of each box about the world y axis, radians."""
    textures: Tensor
    """``[6 + 6M, T, T, 3]`` float textures in [0, 1]."""
    tiles: Tensor
    """``[6 + 6M]`` tile size of each surface's texture, metres."""
    light: Tensor
    """``[3]`` point-light position in the world frame."""
    ambient: float
    """Ambient light level in [0, 1]."""

    @property
    def n_boxes(self) -> int:
        """Number of boxes M."""
        return int(self.box_center.shape[0])

    def inside_box(self, p: Tensor, *, margin: float = 0.0) -> Tensor:
        """``[...]`` bool: points ``p [..., 3]`` (world) inside any box grown by ``margin`` metres."""
        if self.n_boxes == 0:
            return torch.zeros(p.shape[:-1], dtype=torch.bool)
        local = box_local(p[..., None, :] - self.box_center, self.box_yaw)
        return (local.abs() <= self.box_half + margin).all(-1).any(-1)


def box_local(v: Tensor, yaw: Tensor) -> Tensor:
    """World vectors ``v [..., M, 3]`` expressed in the frames of M boxes rotated by ``yaw [M]`` about y."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack((c * x - s * z, y, s * x + c * z), dim=-1)


def box_world(v: Tensor, yaw: Tensor) -> Tensor:
    """Inverse of :func:`box_local`: box-frame vectors ``[..., M, 3]`` back to the world frame."""
    return box_local(v, -yaw)


def _hsv_to_rgb(h: Tensor, s: Tensor, v: Tensor) -> Tensor:
    """``[...]`` hue in [0, 1), saturation, value -> ``[..., 3]`` RGB in [0, 1]."""
    k = torch.stack([(5 + h * 6) % 6, (3 + h * 6) % 6, (1 + h * 6) % 6], dim=-1)
    f = (torch.minimum(k, 4 - k)).clamp(0, 1)
    return v[..., None] - v[..., None] * s[..., None] * f


def _palette(n: int, family: str, gen: torch.Generator) -> Tensor:
    """``[n, 2, 3]`` two colours per texture; training hues avoid purple/magenta (0.70-0.95)."""
    u = torch.rand(n, 2, 3, generator=gen)
    if family == "stripes":
        hue = 0.72 + 0.22 * u[..., 0]
        sat = 0.6 + 0.4 * u[..., 1]
        val = 0.35 + 0.65 * u[..., 2]
    else:
        hue = (u[..., 0] * 0.75 + 0.95) % 1.0  # [0.95, 1) U [0, 0.70)
        sat = 0.7 * u[..., 1]
        val = 0.15 + 0.85 * u[..., 2]
    return _hsv_to_rgb(hue, sat, val)


def _power_noise(n: int, size: int, gen: torch.Generator) -> Tensor:
    """``[n, size, size]`` tileable power-law noise (random exponent 1-3) normalised to [0, 1]."""
    f = torch.fft.fftfreq(size)
    rad = torch.sqrt(f[:, None] ** 2 + f[None, :] ** 2).clamp(min=1.0 / size)
    beta = 1.0 + 2.0 * torch.rand(n, 1, 1, generator=gen)
    spec = torch.complex(torch.randn(n, size, size, generator=gen), torch.randn(n, size, size, generator=gen))
    field = torch.fft.ifft2(spec * rad[None] ** (-beta)).real
    lo = field.amin(dim=(1, 2), keepdim=True)
    hi = field.amax(dim=(1, 2), keepdim=True)
    return (field - lo) / (hi - lo).clamp(min=1e-8)


def make_textures(n: int, *, family: str, size: int, gen: torch.Generator) -> Tensor:
    """``[n, size, size, 3]`` tileable textures of a family (see :data:`FAMILIES`), pre-filtered (blurred)."""
    colours = _palette(n, family, gen)  # [n, 2, 3]
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    angle_k = torch.randint(1, 5, (n, 2), generator=gen).float()  # integer cycles keep stripes tileable
    phase = (xx[None] * angle_k[:, 0, None, None] + yy[None] * angle_k[:, 1, None, None] * (
        torch.randint(0, 2, (n, 1, 1), generator=gen) * 2 - 1)) * (2 * math.pi / size)
    stripes = 0.5 + 0.5 * torch.sign(torch.sin(phase))
    if family == "stripes":
        pattern = stripes
    else:
        noise = _power_noise(n, size, gen)
        cells = torch.randint(1, 4, (n, 1, 1), generator=gen) * 2
        checker = (((xx[None] * cells // size) + (yy[None] * cells // size)) % 2).float()
        blobs = (_power_noise(n, size, gen) > 0.5).float()
        kind = torch.randint(0, 4, (n,), generator=gen)
        stack = torch.stack((noise, stripes, checker, blobs), dim=1)  # [n, 4, S, S]
        pattern = stack[torch.arange(n), kind]
        grain = _power_noise(n, size, gen)
        mix = 0.25 + 0.5 * torch.rand(n, 1, 1, generator=gen)
        pattern = (1 - mix) * pattern + mix * grain  # a second layer everywhere: no surface is flat
        if family == "lowtex":
            pattern = 0.5 + 0.06 * (pattern - 0.5)
    # pre-filter: a 3x3 box blur with wrap-around keeps the tiles seamless and limits aliasing
    p = pattern
    p = (p + p.roll(1, 1) + p.roll(-1, 1)) / 3
    p = (p + p.roll(1, 2) + p.roll(-1, 2)) / 3
    c0, c1 = colours[:, 0, None, None, :], colours[:, 1, None, None, :]
    return (c0 + (c1 - c0) * p[..., None]).clamp(0, 1)


def sample_scene(cfg: SceneConfig, gen: torch.Generator) -> Scene:
    """Draw one room of the family ``cfg`` with the torch generator ``gen`` (deterministic given its state)."""
    lo = torch.tensor(cfg.room_min)
    hi = torch.tensor(cfg.room_max)
    size = lo + (hi - lo) * torch.rand(3, generator=gen)
    m = int(torch.randint(cfg.boxes[0], cfg.boxes[1] + 1, (1,), generator=gen))
    half = 0.5 * (cfg.box_size[0] + (cfg.box_size[1] - cfg.box_size[0]) * torch.rand(m, 3, generator=gen))
    yaw = (torch.rand(m, generator=gen) - 0.5) * math.pi
    margin = half.norm(dim=-1)
    cx = margin + (size[0] - 2 * margin).clamp(min=0) * torch.rand(m, generator=gen)
    cz = margin + (size[2] - 2 * margin).clamp(min=0) * torch.rand(m, generator=gen)
    floating = torch.rand(m, generator=gen) < cfg.float_prob
    lift = torch.where(floating, 0.4 + (size[1] * 0.5) * torch.rand(m, generator=gen), torch.zeros(m))
    cy = -(half[:, 1] + lift)
    center = torch.stack((cx, cy, cz), dim=-1)
    n_surf = 6 + 6 * m
    textures = make_textures(n_surf, family=cfg.family, size=cfg.texture_size, gen=gen)
    tiles = cfg.tile[0] + (cfg.tile[1] - cfg.tile[0]) * torch.rand(n_surf, generator=gen)
    light = torch.stack((size[0] * (0.2 + 0.6 * torch.rand((), generator=gen)),
                         -size[1] * (0.8 + 0.15 * torch.rand((), generator=gen)),
                         size[2] * (0.2 + 0.6 * torch.rand((), generator=gen))))
    ambient = float(0.25 + 0.2 * torch.rand((), generator=gen))
    return Scene(size=size, box_center=center, box_half=half, box_yaw=yaw, textures=textures, tiles=tiles,
                 light=light, ambient=ambient)
