"""Procedural indoor scenes: a box room with textured walls, floor and ceiling, box-shaped furniture, point lights.

World frame: metres, ``z`` up, the floor is ``z = 0``, the room spans ``[0, Lx] x [0, Ly] x [0, Lz]``. Each scene
also carries a *walkway*, an ellipse at camera height that no object comes close to; camera paths follow it.
A scene is fully determined by ``(seed, family)``.
"""

from __future__ import annotations

import colorsys
import zlib
from dataclasses import dataclass, field

import numpy as np
import torch

from synth.families import Family, get_family
from synth.raycast import bake_lightmaps, face_texture_table, quad_layout
from synth.textures import make_texture

TEXTURE_SIZE = 128
"""Texels per texture tile side."""

WALKWAY_CLEARANCE = 0.5
"""Minimum horizontal distance, metres, between any object and the walkway ellipse."""


@dataclass(frozen=True)
class Walkway:
    """The ellipse camera paths follow: ``centre + (rx cos phi, ry sin phi)`` at height ``height``."""

    centre: tuple[float, float]
    """Ellipse centre (x, y), metres."""
    radii: tuple[float, float]
    """Ellipse radii (rx, ry), metres."""
    height: float
    """Mean camera height above the floor, metres."""

    def points(self, n: int = 128) -> np.ndarray:
        """``[n, 2]`` points on the ellipse."""
        phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
        return np.stack([self.centre[0] + self.radii[0] * np.cos(phi),
                         self.centre[1] + self.radii[1] * np.sin(phi)], 1)


@dataclass
class Scene:
    """Geometry, materials and lights of one scene (numpy arrays; torch copies for the ray caster)."""

    seed: int
    """Seed the scene was built from."""
    family: str
    """Family name."""
    room: np.ndarray
    """Room extent ``[3]`` (Lx, Ly, Lz), metres; the room is ``[0, L]`` on each axis."""
    box_centre: np.ndarray
    """Box centres ``[N, 3]``, world."""
    box_half: np.ndarray
    """Box half extents ``[N, 3]`` in the box's own axes."""
    box_yaw: np.ndarray
    """Box rotation about the world z axis ``[N]``, radians."""
    box_texture: np.ndarray
    """Index of box ``k``'s side texture ``[N]`` int (its top/bottom texture is the next one)."""
    textures: np.ndarray
    """Albedo textures ``float32 [6 + 2M, T, T, 3]``: room faces (x-, x+, y-, y+, floor, ceiling), then per object
    (a block, or all parts of a table) its sides and its top/bottom (see :mod:`synth.raycast`)."""
    tile_size: np.ndarray
    """Metres per texture tile ``[6 + 2M]``."""
    light_pos: np.ndarray
    """Point-light positions ``[L, 3]``, world."""
    light_rgb: np.ndarray
    """Point-light colour times intensity ``[L, 3]``."""
    ambient: np.ndarray
    """Ambient light colour ``[3]``."""
    shadows: bool
    """Whether boxes cast shadows."""
    walkway: Walkway
    """Where cameras can move."""
    _torch: dict = field(default_factory=dict, repr=False)

    @property
    def n_boxes(self) -> int:
        """Number of boxes."""
        return len(self.box_centre)

    def box_rotation(self) -> np.ndarray:
        """Box-to-world rotations ``[N, 3, 3]``."""
        c, s = np.cos(self.box_yaw), np.sin(self.box_yaw)
        R = np.zeros((len(c), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        return R

    def tensors(self, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """float32 torch copies of what the ray caster needs, plus the baked light maps (cached per device)."""
        key = str(device)
        if key not in self._torch:
            f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)  # noqa: E731
            T = {
                "room": f(self.room), "box_centre": f(self.box_centre), "box_half": f(self.box_half),
                "box_R": f(self.box_rotation()), "textures": f(self.textures), "tile_size": f(self.tile_size),
                "light_pos": f(self.light_pos), "light_rgb": f(self.light_rgb), "ambient": f(self.ambient),
                "face_texture": face_texture_table(torch.as_tensor(self.box_texture), device),
            }
            with torch.no_grad():
                T["lightmaps"] = bake_lightmaps(T, shadows=self.shadows)
                T["textures_quad"] = quad_layout(T["textures"], wrap=True)
                T["lightmaps_quad"] = quad_layout(T["lightmaps"], wrap=False)
                T["texture_size"] = n_tex = int(self.textures.shape[1])
                T["face_texel_scale"] = n_tex / T["tile_size"][T["face_texture"]]
                T["face_texture_base"] = T["face_texture"] * (n_tex * n_tex)
                T["lightmap_size"] = int(T["lightmaps"].shape[1])
            self._torch[key] = T
        return self._torch[key]

    def inside_object(self, points: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """Whether world points ``[..., 3]`` lie inside a box (grown by ``margin``) or outside the room."""
        p = np.asarray(points, dtype=np.float64)
        out = np.any(p < margin, axis=-1) | np.any(p > self.room - margin, axis=-1)
        if self.n_boxes:
            R = self.box_rotation()
            local = np.einsum("nji,...nj->...ni", R, p[..., None, :] - self.box_centre)
            out |= np.any(np.all(np.abs(local) < self.box_half + margin, axis=-1), axis=-1)
        return out


def scene_rng(seed: int, family: str, stream: str = "scene") -> np.random.Generator:
    """A numpy generator determined by ``(seed, family, stream)`` (stable across runs and platforms)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(family.encode()), zlib.crc32(stream.encode())])


def _box_clear_of(walk_pts: np.ndarray, centre: np.ndarray, half: np.ndarray, yaw: float, clearance: float) -> bool:
    c, s = np.cos(yaw), np.sin(yaw)
    d = walk_pts - centre[:2]
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)
    outside = np.maximum(np.abs(local) - half[:2], 0.0)
    return bool(np.min(np.linalg.norm(outside, axis=1)) >= clearance)


def _pick_kind(rng: np.random.Generator, fam: Family) -> str:
    kinds = [k for k, _ in fam.texture_kinds]
    w = np.array([w for _, w in fam.texture_kinds], dtype=np.float64)
    return str(rng.choice(kinds, p=w / w.sum()))


def build_scene(*, seed: int, family: str = "apartment") -> Scene:
    """Build the scene of ``(seed, family)``: room, walkway, boxes placed clear of the walkway, textures, lights."""
    fam = get_family(family)
    rng = scene_rng(seed, family)
    L = np.array([rng.uniform(*fam.room_size), rng.uniform(*fam.room_size), rng.uniform(*fam.room_height)])
    margin = 0.8
    rx = rng.uniform(0.45, 0.7) * (L[0] / 2 - margin)
    ry = rng.uniform(0.45, 0.7) * (L[1] / 2 - margin)
    walk = Walkway(centre=(float(L[0] / 2 + rng.uniform(-0.2, 0.2)), float(L[1] / 2 + rng.uniform(-0.2, 0.2))),
                   radii=(float(max(rx, 0.5)), float(max(ry, 0.5))),
                   height=float(min(rng.uniform(1.1, 1.6), L[2] - 0.5)))
    walk_pts = walk.points(256)
    n_target = int(rng.integers(fam.n_boxes[0], fam.n_boxes[1] + 1))
    centres, halves, yaws, groups = [], [], [], []
    n_groups = 0
    tries = 0
    while n_groups < n_target and tries < 400:
        tries += 1
        table = rng.random() < fam.tables
        half = np.array([rng.uniform(*fam.box_footprint), rng.uniform(*fam.box_footprint),
                         rng.uniform(*fam.box_height)]) / 2
        if table:
            half = np.array([max(half[0] * 1.2, 0.3), max(half[1] * 1.2, 0.3), rng.uniform(0.34, 0.39)])
        yaw = float(rng.uniform(0, np.pi)) if rng.random() < 0.7 else 0.0
        r = float(np.hypot(half[0], half[1]))
        if rng.random() < 0.5:  # against a wall
            side = int(rng.integers(4))
            along = rng.uniform(r, (L[1] if side < 2 else L[0]) - r)
            off = rng.uniform(0.02, 0.3) + (half[0] if side < 2 else half[1])
            yaw = 0.0 if rng.random() < 0.6 else yaw
            pos = [[off, along], [L[0] - off, along], [along, off], [along, L[1] - off]][side]
        else:
            pos = [rng.uniform(r, L[0] - r), rng.uniform(r, L[1] - r)]
        z = half[2]
        if not table and rng.random() < fam.floating:
            z = rng.uniform(half[2] + 0.3, max(half[2] + 0.31, L[2] - half[2] - 0.2))
        centre = np.array([pos[0], pos[1], z])
        if np.any(centre[:2] - r < 0) or np.any(centre[:2] + r > L[:2]) or centre[2] + half[2] > L[2]:
            continue
        if not _box_clear_of(walk_pts, centre, half, yaw, WALKWAY_CLEARANCE):
            continue
        if table:  # a 4 cm top on four 5 cm legs, all turned by the same yaw
            top_h, leg = 0.02, 0.025
            height = 2 * half[2]
            parts = [(np.array([0.0, 0.0, height - top_h]), np.array([half[0], half[1], top_h]))]
            leg_half = np.array([leg, leg, (height - 2 * top_h) / 2])
            for sx in (-1, 1):
                for sy in (-1, 1):
                    parts.append((np.array([sx * (half[0] - 2 * leg), sy * (half[1] - 2 * leg), leg_half[2]]),
                                  leg_half))
            c, s_ = np.cos(yaw), np.sin(yaw)
            for off_local, h in parts:
                off_world = np.array([c * off_local[0] - s_ * off_local[1], s_ * off_local[0] + c * off_local[1],
                                      off_local[2]])
                centres.append(np.array([pos[0], pos[1], 0.0]) + off_world)
                halves.append(h)
                yaws.append(yaw)
                groups.append(n_groups)
        else:
            centres.append(centre)
            halves.append(half)
            yaws.append(yaw)
            groups.append(n_groups)
        n_groups += 1
    n = len(centres)
    tex, tiles = [], []
    for _ in range(6 + 2 * n_groups):
        tex.append(make_texture(rng, kind=_pick_kind(rng, fam), palette=fam.palette, size=TEXTURE_SIZE,
                                contrast=float(rng.uniform(*fam.contrast)), grain=fam.grain))
        tiles.append(rng.uniform(*fam.tile_size))
    n_lights = int(rng.integers(fam.n_lights[0], fam.n_lights[1] + 1))
    light_pos = np.stack([[rng.uniform(0.2, 0.8) * L[0], rng.uniform(0.2, 0.8) * L[1], L[2] - 0.15]
                          for _ in range(n_lights)])
    lights = []
    for _ in range(n_lights):
        a, b = fam.light_hues[int(rng.integers(len(fam.light_hues)))]
        rgb = np.array(colorsys.hsv_to_rgb(rng.uniform(a, b) % 1.0, rng.uniform(*fam.light_saturation), 1.0))
        lights.append(rgb * rng.uniform(*fam.light_intensity))
    amb = np.full(3, rng.uniform(*fam.ambient))
    return Scene(seed=int(seed), family=family, room=L, box_centre=np.asarray(centres).reshape(n, 3),
                 box_half=np.asarray(halves).reshape(n, 3), box_yaw=np.asarray(yaws, dtype=np.float64).reshape(n),
                 box_texture=6 + 2 * np.asarray(groups, dtype=np.int64).reshape(n),
                 textures=np.stack(tex).astype(np.float32), tile_size=np.asarray(tiles), light_pos=light_pos,
                 light_rgb=np.asarray(lights), ambient=amb, shadows=fam.shadows, walkway=walk)
