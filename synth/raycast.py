"""Vectorised torch ray caster for :class:`~synth.scene.Scene`: room (inside of a box) + oriented boxes.

Every surface point belongs to a *face*: room faces ``0..5`` (x-, x+, y-, y+, floor, ceiling), then six faces
per box ``6 + 6k + 2*axis + (positive side)`` in the box's own axes. Faces map to albedo textures (room face ``f``
-> texture ``f``; box ``k`` sides -> ``box_texture[k]``, top/bottom -> ``box_texture[k] + 1``; the parts of one
object share their textures) that tile every ``tile_size``
metres, and to a per-face *light map* baked once per scene (ambient + point lights with distance falloff and box
shadows; Lambertian, hence view-independent: a surface point has the same colour in every frame).

Two casting paths give identical results: :func:`cast` for arbitrary rays, and :func:`cast_frames` for whole
camera images, which only tests the pixels inside each box's projected bounding rectangle (the speed path).
Ray parameters ``t`` are in units of the direction vectors: with camera rays whose camera-frame ``z`` is 1, ``t``
is the depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

_EPS = 1e-6
FALLOFF = 3.0
"""Metres at which a point light's intensity has fallen to a half."""
LIGHTMAP_SIZE = 48
"""Light-map texels per face side."""

_OTHER = ((1, 2), (0, 2), (0, 1))


@dataclass
class Hits:
    """Ray-cast results, one entry per ray (flattened)."""

    t: torch.Tensor
    """Ray parameter of the first hit ``[R]`` (finite: the room is closed)."""
    face: torch.Tensor
    """Face index ``[R]`` int64 (see the module docstring)."""
    uv: torch.Tensor
    """Texture coordinates of the hit on its face, metres ``[R, 2]``."""
    uv_face: torch.Tensor
    """Normalised face coordinates in ``[0, 1]^2`` ``[R, 2]`` (for the light map)."""


def face_texture_table(box_texture: torch.Tensor, device: torch.device | str = "cpu") -> torch.Tensor:
    """Texture index of every face ``[6 + 6N]`` int64, from each box's first texture index ``[N]``."""
    n_boxes = int(box_texture.shape[0])
    room = torch.arange(6)
    first = torch.as_tensor(box_texture, dtype=torch.long).repeat_interleave(6)
    axis = torch.arange(6).repeat(n_boxes) // 2
    boxes = first + (axis == 2).long()
    return torch.cat([room, boxes]).to(device)


def _safe_inv(d: torch.Tensor) -> torch.Tensor:
    """``1 / d``; IEEE infinities for zero components are what the slab test needs."""
    return torch.reciprocal(d)


def _other_axes(device: torch.device) -> torch.Tensor:
    return torch.tensor(_OTHER, device=device)


def cast_room(origins: torch.Tensor, dirs: torch.Tensor, room: torch.Tensor) -> Hits:
    """Exit point of rays (starting inside the room) through its walls, floor or ceiling."""
    pos_side = dirs > 0
    # distance to the wall ahead on each axis: (L - o) / d for d > 0, (0 - o) / d otherwise (always >= 0 inside)
    t_axes = torch.where(pos_side, room - origins, -origins).div_(dirs)
    t_axes = torch.where(t_axes > 0, t_axes, torch.full((), float("inf"), dtype=dirs.dtype))
    t, axis = t_axes.min(dim=-1)
    face = 2 * axis + torch.gather(pos_side, -1, axis[..., None])[..., 0]
    p = torch.addcmul(origins, t[..., None], dirs)
    other = _other_axes(dirs.device)[axis]
    uv = torch.gather(p, -1, other)
    uv_face = uv / room[other]
    return Hits(t=t, face=face, uv=uv, uv_face=uv_face)


def _slab(o_l: torch.Tensor, d_l: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    inv = _safe_inv(d_l)
    t1 = (-h - o_l) * inv
    t2 = (h - o_l) * inv
    tnear, axis = torch.minimum(t1, t2).max(dim=-1)
    tfar = torch.maximum(t1, t2).min(dim=-1).values
    return tnear, tfar, axis


def _box_face_coords(o_l: torch.Tensor, d_l: torch.Tensor, t: torch.Tensor, axis: torch.Tensor, h: torch.Tensor,
                     k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Face id, texture uv (metres) and normalised face uv of box hits (all arguments per hit)."""
    pl = o_l + t[..., None] * d_l
    positive = torch.gather(d_l, -1, axis[..., None])[..., 0] < 0  # entering through the + face
    face = 6 + 6 * k + 2 * axis + positive.long()
    other = _other_axes(d_l.device)[axis]
    hh = h.expand_as(pl) if h.dim() < pl.dim() else h
    uv = torch.gather(pl + hh, -1, other)
    uv_face = uv / torch.gather(2 * hh, -1, other)
    return face, uv, uv_face


def cast(origins: torch.Tensor, dirs: torch.Tensor, T: dict) -> Hits:
    """First hit of arbitrary rays ``origins [R, 3]``, ``dirs [R, 3]`` (world) with the scene tensors ``T``."""
    hits = cast_room(origins, dirs, T["room"])
    n = T["box_centre"].shape[0]
    if n == 0:
        return hits
    R_b, c, h = T["box_R"], T["box_centre"], T["box_half"]
    o_l = torch.einsum("rj,njk->rnk", origins, R_b) - torch.einsum("nj,njk->nk", c, R_b)[None]
    d_l = torch.einsum("rj,njk->rnk", dirs, R_b)
    tnear, tfar, axis = _slab(o_l, d_l, h[None])
    tb = torch.where((tnear <= tfar) & (tnear > _EPS), tnear, torch.full((), float("inf"), dtype=dirs.dtype))
    t_box, k = tb.min(dim=-1)
    use = t_box < hits.t
    idx = use.nonzero()[:, 0]
    if len(idx):
        kk = k[idx]
        face, uv, uv_face = _box_face_coords(o_l[idx, kk], d_l[idx, kk], t_box[idx], axis[idx, kk], h[kk], kk)
        hits.t = torch.where(use, t_box, hits.t)
        hits.face[idx] = face
        hits.uv[idx] = uv
        hits.uv_face[idx] = uv_face
    return hits


def _box_corners(T: dict) -> torch.Tensor:
    signs = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                         dtype=T["box_half"].dtype, device=T["box_half"].device)
    local = signs[None] * T["box_half"][:, None]  # [N, 8, 3]
    return torch.einsum("nij,nkj->nki", T["box_R"], local) + T["box_centre"][:, None]


def cast_frames(T_world_cam: torch.Tensor, rays: torch.Tensor, T: dict, *, fx: float, fy: float, cx: float,
                cy: float) -> Hits:
    """Cast whole images: poses ``[B, 4, 4]``, camera rays ``[H, W, 3]`` (z = 1). Results are ``[B, H, W, ...]``.

    Boxes are only tested on the pixels of their projected bounding rectangle (all pixels if a corner is behind
    the camera), which gives the same hits as :func:`cast` at a fraction of the cost.
    """
    B = T_world_cam.shape[0]
    H, W, _ = rays.shape
    Rwc = T_world_cam[:, :3, :3]
    o = T_world_cam[:, :3, 3]
    dirs = torch.einsum("bij,hwj->bhwi", Rwc, rays)
    hits = cast_room(o[:, None, None, :].expand_as(dirs), dirs, T["room"])
    n = T["box_centre"].shape[0]
    if n == 0:
        return hits
    R_b, c, h = T["box_R"], T["box_centre"], T["box_half"]
    corners = _box_corners(T)  # [N, 8, 3] world
    cam = torch.einsum("bji,bnkj->bnki", Rwc, corners[None] - o[:, None, None, :])  # [B, N, 8, 3] camera frame
    z = cam[..., 2]
    near = 1e-3
    zs = z.clamp_min(near)
    u = fx * cam[..., 0] / zs + cx
    v = fy * cam[..., 1] / zs + cy
    behind = (z <= near)
    all_behind = behind.all(-1).tolist()
    any_behind = behind.any(-1).tolist()
    u0s = u.min(-1).values.floor().clamp(0, W).long().tolist()
    u1s = (u.max(-1).values.ceil() + 1).clamp(0, W).long().tolist()
    v0s = v.min(-1).values.floor().clamp(0, H).long().tolist()
    v1s = (v.max(-1).values.ceil() + 1).clamp(0, H).long().tolist()
    o_ls = torch.einsum("bnj,njk->bnk", o[:, None, :] - c[None], R_b)  # ray origins in each box's frame
    t_best = hits.t.clone()  # nearest hit so far (room exit, then boxes)
    k_best = torch.full((B, H, W), -1, dtype=torch.long)  # box hit at each pixel, -1 = the room
    for b in range(B):
        for kb in range(n):
            if all_behind[b][kb]:
                continue
            if any_behind[b][kb]:
                u0, u1, v0, v1 = 0, W, 0, H
            else:
                u0, u1, v0, v1 = u0s[b][kb], u1s[b][kb], v0s[b][kb], v1s[b][kb]
                if u0 >= u1 or v0 >= v1:
                    continue
            d_l = dirs[b, v0:v1, u0:u1] @ R_b[kb]
            tnear, tfar, _ = _slab(o_ls[b, kb], d_l, h[kb])
            t_cur = t_best[b, v0:v1, u0:u1]
            hit = (tnear <= tfar) & (tnear > _EPS) & (tnear < t_cur)
            t_best[b, v0:v1, u0:u1] = torch.where(hit, tnear, t_cur)
            k_best[b, v0:v1, u0:u1] = torch.where(hit, kb, k_best[b, v0:v1, u0:u1])
    # face and surface coordinates of all box hits in one vectorised pass
    sel = (k_best >= 0).reshape(-1).nonzero()[:, 0]
    if len(sel):
        k = k_best.reshape(-1)[sel]
        fb = sel // (H * W)
        d_l = torch.einsum("rj,rjk->rk", dirs.reshape(-1, 3)[sel], R_b[k])
        o_l = o_ls[fb, k]
        tnear, _, axis = _slab(o_l, d_l, h[k])
        face, uv, uv_face = _box_face_coords(o_l, d_l, tnear, axis, h[k], k)
        hits.t = hits.t.reshape(-1)
        hits.t[sel] = tnear
        hits.t = hits.t.reshape(B, H, W)
        hits.face.reshape(-1)[sel] = face
        hits.uv.reshape(-1, 2)[sel] = uv
        hits.uv_face.reshape(-1, 2)[sel] = uv_face
    return hits


def quad_layout(img: torch.Tensor, *, wrap: bool) -> torch.Tensor:
    """``[S, n, n, C]`` -> ``[S * n * n, 4 * C]``: each texel with its right, lower and lower-right neighbours
    (wrapped or clamped at the border), so that a bilinear lookup is a single gather."""
    if wrap:
        right = torch.roll(img, -1, dims=2)
        down = torch.roll(img, -1, dims=1)
    else:
        right = torch.cat([img[:, :, 1:], img[:, :, -1:]], dim=2)
        down = torch.cat([img[:, 1:], img[:, -1:]], dim=1)
    diag = torch.cat([right[:, 1:], right[:, -1:]], dim=1) if not wrap else torch.roll(right, -1, dims=1)
    S, n, _, C = img.shape
    return torch.cat([img, right, down, diag], dim=-1).reshape(S * n * n, 4 * C).contiguous()


def _bilinear(quad: torch.Tensor, base: torch.Tensor, x: torch.Tensor, n: int, *, wrap: bool) -> torch.Tensor:
    """Bilinear lookup in a :func:`quad_layout` table of image ``base // (n*n)`` at texel coordinates ``x [R, 2]``."""
    if wrap:
        x0 = torch.floor(x)
        f = x - x0
        i0 = x0.to(torch.int64)
        i0 = i0 & (n - 1) if n & (n - 1) == 0 else i0 % n  # power-of-two sizes wrap with a mask
    else:
        x = x.clamp(0, n - 1)
        x0 = torch.floor(x)
        f = x - x0
        i0 = x0.to(torch.int64)
    c = quad.shape[1] // 4
    q = quad.index_select(0, base + i0[:, 1] * n + i0[:, 0])
    fu, fv = f[:, 0:1], f[:, 1:2]
    top = torch.lerp(q[:, :c], q[:, c:2 * c], fu)
    bottom = torch.lerp(q[:, 2 * c:3 * c], q[:, 3 * c:], fu)
    return torch.lerp(top, bottom, fv)


def shade(hits: Hits, T: dict) -> torch.Tensor:
    """Linear RGB (albedo x baked light) of flattened hits: ``[R, 3]``, not clipped."""
    face = hits.face.reshape(-1)
    n = T["texture_size"]
    x = hits.uv.reshape(-1, 2) * T["face_texel_scale"].index_select(0, face)[:, None] - 0.5
    albedo = _bilinear(T["textures_quad"], T["face_texture_base"].index_select(0, face), x, n, wrap=True)
    m = T["lightmap_size"]
    light = _bilinear(T["lightmaps_quad"], face * (m * m), hits.uv_face.reshape(-1, 2) * m - 0.5, m, wrap=False)
    return albedo.mul_(light)


def face_points(T: dict, m: int = LIGHTMAP_SIZE) -> tuple[torch.Tensor, torch.Tensor]:
    """World positions ``[F, m, m, 3]`` of light-map texel centres and the faces' inward/outward normals ``[F, 3]``."""
    room = T["room"]
    g = (torch.arange(m, dtype=room.dtype) + 0.5) / m
    gv, gu = torch.meshgrid(g, g, indexing="ij")  # row = v (second coord), column = u (first coord)
    pts, normals = [], []
    for f in range(6):
        axis, pos = f // 2, f % 2
        a, b = _OTHER[axis]
        p = torch.zeros(m, m, 3, dtype=room.dtype)
        p[..., a] = gu * room[a]
        p[..., b] = gv * room[b]
        p[..., axis] = room[axis] * pos
        nrm = torch.zeros(3, dtype=room.dtype)
        nrm[axis] = -1.0 if pos else 1.0
        pts.append(p)
        normals.append(nrm)
    n_box = T["box_centre"].shape[0]
    for k in range(n_box):
        h, Rk, ck = T["box_half"][k], T["box_R"][k], T["box_centre"][k]
        for f in range(6):
            axis, pos = f // 2, f % 2
            a, b = _OTHER[axis]
            p = torch.zeros(m, m, 3, dtype=room.dtype)
            p[..., a] = (gu * 2 - 1) * h[a]
            p[..., b] = (gv * 2 - 1) * h[b]
            p[..., axis] = h[axis] * (1 if pos else -1)
            nrm = torch.zeros(3, dtype=room.dtype)
            nrm[axis] = 1.0 if pos else -1.0
            pts.append(p @ Rk.T + ck)
            normals.append(Rk @ nrm)
    return torch.stack(pts), torch.stack(normals)


def bake_lightmaps(T: dict, *, shadows: bool, m: int = LIGHTMAP_SIZE) -> torch.Tensor:
    """Irradiance ``[F, m, m, 3]`` at every face's light-map texels: ambient + sum of point lights."""
    pts, normals = face_points(T, m)
    F = pts.shape[0]
    p = pts.reshape(-1, 3)
    nrm = normals[:, None, :].expand(F, m * m, 3).reshape(-1, 3)
    light = T["ambient"].expand(p.shape[0], 3).clone()
    n_box = T["box_centre"].shape[0]
    for pos, rgb in zip(T["light_pos"], T["light_rgb"], strict=True):
        to_l = pos - p
        dist = to_l.norm(dim=-1).clamp_min(1e-6)
        w = ((nrm * to_l).sum(-1) / dist).clamp_min(0.0) / (1.0 + (dist / FALLOFF) ** 2)
        if shadows and n_box:
            o = p + 1e-4 * nrm
            R_b, c, h = T["box_R"], T["box_centre"], T["box_half"]
            o_l = torch.einsum("rj,njk->rnk", o, R_b) - torch.einsum("nj,njk->nk", c, R_b)[None]
            d_l = torch.einsum("rj,njk->rnk", to_l, R_b)
            tnear, tfar, _ = _slab(o_l, d_l, h[None])
            blocked = ((tnear <= tfar) & (tfar > 1e-5) & (tnear < 1.0)).any(dim=-1)
            w = torch.where(blocked, torch.zeros((), dtype=w.dtype), w)
        light = light + w[:, None] * rgb
    return light.reshape(F, m, m, 3)
