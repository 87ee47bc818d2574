"""Training pairs from the project's synthetic sequences (``synth/``): two frames of one camera path.

This is the distribution the tracker sees (a frame against a recent keyframe) in the same scene families as the
bundled demo sequence and the tuner's held-out split. Per chunk: one scene ``build_scene(seed, family)``, one
camera path, and pairs ``(i, i +- gap)`` with ``gap`` uniform in ``1..max_gap`` frames; ``difficulty = gap /
max_gap``. Pairs whose view-2 pixels have fewer than ``min_overlap`` valid correspondences are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from synth.families import get_family
from synth.paths import PathOptions, camera_path
from synth.render import render
from synth.scene import build_scene
from training.pairs import PairConfig, pair_geometry


@dataclass(frozen=True)
class SynthSource:
    """Pairs from ``synth`` camera paths."""

    family: str = "apartment"
    """A ``synth.families`` family (training families: apartment, office, workshop; held out: neon, lowtex), or
    several joined by commas (``apartment,office,workshop``): chunk ``c`` of a pool then uses family
    ``c mod n`` of the list."""
    path_frames: int = 240
    """Poses per camera path (30 frames/s)."""
    max_gap: int = 20
    """Largest frame gap of a pair."""

    @property
    def families(self) -> tuple[str, ...]:
        """The family names of ``family`` (one or several, comma-separated)."""
        return tuple(name.strip() for name in self.family.split(","))

    def family_of_chunk(self, seed: int) -> str:
        """The family a chunk seeded by ``seed`` renders (cycles through :attr:`families`)."""
        names = self.families
        return names[seed % len(names)]

    def check(self) -> None:
        """Raise ``ValueError`` for an unknown family or bad ranges."""
        for name in self.families:
            get_family(name)
        if self.path_frames < 2 or not 1 <= self.max_gap < self.path_frames:
            raise ValueError("synth source needs path_frames >= 2 and 1 <= max_gap < path_frames")


def synth_pair_config(width: int = 128, height: int = 96, *, hfov_deg: float = 65.0, **kw) -> PairConfig:
    """A :class:`PairConfig` whose focal length equals ``synth``'s for that size and field of view."""
    focal = (width / 2) / float(np.tan(np.deg2rad(hfov_deg) / 2))
    return PairConfig(width=width, height=height, focal=focal, **kw)


def render_synth_chunk(source: SynthSource, pairs: PairConfig, *, seed: int, n: int) -> dict[str, np.ndarray]:
    """``n`` pairs from one scene and path (seeded by ``seed``), as pool arrays (rgb, depth, pose, difficulty)."""
    cam = pairs.camera()
    rng = np.random.default_rng(seed)
    family = source.family_of_chunk(seed)
    out: dict[str, list] = {"rgb": [], "depth": [], "pose": [], "difficulty": []}
    attempt = 0
    while len(out["pose"]) < n:
        scene = build_scene(seed=seed * 7919 + attempt, family=family)
        path = camera_path(scene, seed=seed * 7919 + attempt, options=PathOptions(n_frames=source.path_frames))
        attempt += 1
        want = 2 * (n - len(out["pose"]))
        gap = rng.integers(1, source.max_gap + 1, size=want)
        i = rng.integers(0, source.path_frames, size=want)
        j = np.where(rng.random(want) < 0.5, i + gap, i - gap)
        ok = (j >= 0) & (j < source.path_frames)
        i, j, gap = i[ok], j[ok], gap[ok]
        frames = np.unique(np.concatenate((i, j)))
        r = render(scene, T_world_cam=path[frames], intrinsics=cam, noise=pairs.noise, noise_seed=seed)
        where = {int(f): k for k, f in enumerate(frames)}
        for a, b, g in zip(i, j, gap, strict=True):
            if len(out["pose"]) >= n:
                break
            T12 = np.linalg.inv(path[a]) @ path[b]
            d1, d2 = r.depth[where[int(a)]], r.depth[where[int(b)]]
            corr = pair_geometry(torch.from_numpy(d1), torch.from_numpy(d2), torch.from_numpy(T12).float(),
                                 cam)["corr"]
            if float((corr >= 0).float().mean()) < pairs.min_overlap or float(min(d1.min(), d2.min())) < 0.1:
                continue
            out["rgb"].append(np.stack((r.rgb[where[int(a)]], r.rgb[where[int(b)]])))
            out["depth"].append(np.stack((d1, d2)).astype(np.float32))
            out["pose"].append(T12.astype(np.float32))
            out["difficulty"].append(np.float32(g / source.max_gap))
        if attempt > 50:
            raise RuntimeError(f"could not draw {n} overlapping pairs from synth family {family!r}")
    return {k: np.stack(v) for k, v in out.items()}
