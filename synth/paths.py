"""Smooth hand-held-like camera paths through a scene, as ``T_world_cam`` (OpenCV camera axes) ``[N, 4, 4]``.

The camera walks along the scene's walkway ellipse (perturbed by a few smooth periodic terms), looking either
towards the middle of the room or out towards the walls, with small periodic "hand shake" in position and angle.
A *loop* path covers the whole ellipse and returns to its start pose (every term is periodic in the phase), so
the last frame is one step before the first; an open path covers only part of it. A loop too long for the
sequence at walking speed is walked on a smaller ellipse (down to 35 % of the walkway), or, when that is not
enough or would come close to an object, replaced by an open path. The walking speed is bounded
(``speed`` m/s at ``fps``) so consecutive frames overlap like a real hand-held video.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.scene import Scene, scene_rng


@dataclass(frozen=True)
class PathOptions:
    """Options of :func:`camera_path`."""

    n_frames: int = 300
    """Number of poses."""
    fps: float = 30.0
    """Frames per second (sets the step length together with ``speed``)."""
    speed: float = 0.6
    """Walking speed, metres per second (upper bound; short loops are slower)."""
    loop: bool | None = None
    """Close a loop back to the start (None: decided by the seed, about half of the paths)."""
    look: str | None = None
    """"inward" (towards the room centre), "outward" (towards the walls) or None (decided by the seed)."""
    shake: float = 1.0
    """Scale of the hand-shake jitter (0 = perfectly smooth)."""


def look_at(position: np.ndarray, target: np.ndarray, *, up: np.ndarray | None = None,
            roll: np.ndarray | float = 0.0) -> np.ndarray:
    """Camera-to-world ``[..., 4, 4]`` of cameras at ``position`` looking at ``target`` (world z up), OpenCV axes,
    rotated by ``roll`` radians about the viewing direction."""
    position = np.asarray(position, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    fwd = target - position
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(fwd, right)
    roll = np.broadcast_to(np.asarray(roll, dtype=np.float64), fwd.shape[:-1])[..., None]
    r2 = np.cos(roll) * right + np.sin(roll) * down
    d2 = -np.sin(roll) * right + np.cos(roll) * down
    T = np.zeros((*fwd.shape[:-1], 4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = r2, d2, fwd, position
    T[..., 3, 3] = 1.0
    return T


def _periodic(rng: np.random.Generator, phi: np.ndarray, freqs: range, amp: float) -> np.ndarray:
    out = np.zeros_like(phi)
    for k in freqs:
        out += rng.normal(0, amp / np.sqrt(len(freqs))) * np.sin(k * phi + rng.uniform(0, 2 * np.pi))
    return out


def camera_path(scene: Scene, *, seed: int, options: PathOptions | None = None) -> np.ndarray:
    """Poses ``T_world_cam [n_frames, 4, 4]`` float64 of a path in ``scene`` (deterministic in ``seed``)."""
    o = options or PathOptions()
    if o.n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {o.n_frames}")
    rng = scene_rng(seed, scene.family, "path")
    loop = bool(rng.random() < 0.5) if o.loop is None else o.loop
    look = ("inward" if rng.random() < 0.6 else "outward") if o.look is None else o.look
    if look not in ("inward", "outward"):
        raise ValueError(f"look must be 'inward' or 'outward', got {look!r}")
    w = scene.walkway
    rx, ry = w.radii
    circumference = np.pi * (3 * (rx + ry) - np.sqrt((3 * rx + ry) * (rx + 3 * ry)))
    travel = o.speed * o.n_frames / o.fps
    direction = 1.0 if rng.random() < 0.5 else -1.0
    phi0 = rng.uniform(0, 2 * np.pi)
    open_span = min(2 * np.pi * 0.85, 2 * np.pi * travel / circumference)
    shrink = min(1.0, travel / circumference)
    # candidates in order: a loop at walking speed (on a smaller ellipse when the sequence is short), else an open
    # arc of the full ellipse; a shrunk loop is only used when it stays clear of every object
    candidates = [(True, shrink)] if loop and shrink >= 0.35 else []
    candidates.append((False, 1.0))
    cx, cy = w.centre
    for is_loop, s in candidates:
        span = 2 * np.pi if is_loop else open_span
        steps = np.arange(o.n_frames) / (o.n_frames if is_loop else max(o.n_frames - 1, 1))
        phi = phi0 + direction * span * steps
        prng = scene_rng(seed, scene.family, "path-shape")
        a = 0.12 * s
        x = cx + s * rx * np.cos(phi) + _periodic(prng, phi, range(2, 4), a)
        y = cy + s * ry * np.sin(phi) + _periodic(prng, phi, range(2, 4), a)
        z = w.height + _periodic(prng, phi, range(1, 3), 0.1)
        sh = 0.004 * o.shake
        pos = np.stack([x, y, z], 1) + np.stack([_periodic(prng, phi, range(17, 23), sh) for _ in range(3)], 1)
        if not (is_loop and s < 1.0) or not scene.inside_object(pos, margin=0.3).any():
            break
    if look == "inward":
        tgt = np.stack([cx + _periodic(rng, phi, range(1, 3), 0.4), cy + _periodic(rng, phi, range(1, 3), 0.4),
                        0.8 + _periodic(rng, phi, range(1, 3), 0.2)], 1)
        # look across the room: aim past the centre so the far wall is in view
        tgt = tgt + 0.5 * (tgt - pos) * np.array([1.0, 1.0, 0.0])
    else:
        out = np.stack([np.cos(phi) / rx, np.sin(phi) / ry, np.zeros_like(phi)], 1)
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        tang = direction * np.stack([-rx * np.sin(phi), ry * np.cos(phi), np.zeros_like(phi)], 1)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        dir_ = out + 0.6 * tang
        tgt = pos + 2.0 * dir_ + np.stack([np.zeros_like(phi), np.zeros_like(phi),
                                           -0.4 + _periodic(rng, phi, range(1, 3), 0.25)], 1)
    tgt = tgt + np.stack([_periodic(rng, phi, range(13, 19), 0.02 * o.shake) for _ in range(3)], 1)
    roll = _periodic(rng, phi, range(1, 3), np.deg2rad(3.0)) + _periodic(rng, phi, range(11, 15),
                                                                         np.deg2rad(0.4) * o.shake)
    return look_at(pos, tgt, roll=roll)
