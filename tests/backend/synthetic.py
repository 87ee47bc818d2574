"""Synthetic keyframe graphs with exact correspondences, for the solver's tests and ``bench/backend.py``.

Two constructions, both noise-free so that the true poses are an exact zero-residual solution:

* :func:`ray_graph` (uncalibrated): a ring of world points; keyframe ``i`` sees a window of them, its pixels a random
  permutation of that window, so consecutive keyframes overlap and the last ones close the loop with the first.
* :func:`rectified_graph` (calibrated): cameras on the x axis with identity rotations; each edge owns a set of image
  rows whose depths give an integer disparity, so that matched pixels project exactly onto integer pixel centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from backend.graph import KeyframeGraph, PairMatches
from geometry import sim3
from geometry.camera import Intrinsics, camera_rays


@dataclass(frozen=True)
class SyntheticGraph:
    """A keyframe graph with ground truth."""

    poses_gt: torch.Tensor
    """``[N, 8]`` true ``T_world_cam``."""
    points: torch.Tensor
    """``[N, HW, 3]`` pointmaps, each in its own camera frame."""
    conf: torch.Tensor
    """``[N, HW]`` average confidences (all > 1)."""
    graph: KeyframeGraph
    """Edges with their correspondences."""
    intrinsics: Intrinsics | None
    """Camera of the calibrated construction (None for the ray graph)."""


def random_poses(n: int, *, generator: torch.Generator, dtype: torch.dtype = torch.float64,
                 rot: float = 0.3, trans: float = 1.0, log_scale: float = 0.3) -> torch.Tensor:
    """``[n, 8]`` random Sim(3) poses: rotation angles up to ~``rot`` rad, translations ~``trans``, scales
    ``exp(U(-log_scale, log_scale))``."""
    xi = torch.empty(n, 7, dtype=torch.float64)
    xi[:, :3] = (torch.rand(n, 3, generator=generator, dtype=torch.float64) * 2 - 1) * trans
    xi[:, 3:6] = (torch.rand(n, 3, generator=generator, dtype=torch.float64) * 2 - 1) * rot
    xi[:, 6] = (torch.rand(n, generator=generator, dtype=torch.float64) * 2 - 1) * log_scale
    return sim3.exp(xi).to(dtype)


def perturb(poses: torch.Tensor, *, generator: torch.Generator, rot: float, trans: float, log_scale: float,
            keep: int = 1) -> torch.Tensor:
    """``Exp(noise)·T`` for every pose but the first ``keep`` (noise uniform within the given bounds)."""
    n = poses.shape[0]
    noise = random_poses(n, generator=generator, dtype=poses.dtype, rot=rot, trans=trans, log_scale=log_scale)
    out = sim3.compose(noise, poses)
    out[:keep] = poses[:keep]
    return out


def ray_graph(*, n_keyframes: int, width: int, height: int, overlap: float = 0.7, extra_edges: int = 1,
              loop_every: int = 0, invalid_frac: float = 0.1, seed: int = 0,
              extra_pairs: tuple[tuple[int, int], ...] = (),
              dtype: torch.dtype = torch.float64) -> SyntheticGraph:
    """Ray-mode graph: ``n_keyframes`` keyframes of ``width x height`` pixels.

    Keyframe ``i`` observes world points ``[i·shift, i·shift + HW)`` of a ring of ``N·shift`` points
    (``shift = (1 - overlap)·HW``). Edges: ``(i - d, i)`` for ``d = 1 .. 1 + extra_edges``, plus, if
    ``loop_every > 0``, an edge from every ``loop_every``-th keyframe to the keyframe across the ring's seam that
    overlaps it most, and the edges ``extra_pairs`` ``(i, j)`` (e.g. ``(0, N - 1)``: the last keyframe's window
    wraps onto the first one's). A fraction ``invalid_frac`` of matches is marked invalid at random. Qualities lie
    in [2, 6].
    """
    g = torch.Generator().manual_seed(seed)
    hw = width * height
    shift = max(1, int(round((1.0 - overlap) * hw)))
    n_world = max(n_keyframes * shift, hw)
    world = (torch.rand(n_world, 3, generator=g, dtype=torch.float64) * 2 - 1) * 3.0
    world[:, 2] += 5.0
    poses = random_poses(n_keyframes, generator=g, rot=0.2, trans=0.5, log_scale=0.3)
    perm = torch.stack([torch.randperm(hw, generator=g) for _ in range(n_keyframes)])
    inv_perm = torch.argsort(perm, dim=1)
    pid = (torch.arange(n_keyframes)[:, None] * shift + perm) % n_world
    points = sim3.act(sim3.inverse(poses)[:, None, :], world[pid])
    conf = 1.0 + torch.rand(n_keyframes, hw, generator=g, dtype=torch.float64) * 4
    quality = 2.0 + torch.rand(n_keyframes, hw, generator=g, dtype=torch.float64) * 4
    pairs: set[tuple[int, int]] = set()
    for j in range(n_keyframes):
        for d in range(1, 2 + extra_edges):
            if j - d >= 0:
                pairs.add((j - d, j))
        if loop_every > 0 and j % loop_every == 0:
            # The keyframe whose window wraps onto j's window.
            for i in range(n_keyframes):
                if i != j and abs(i - j) > 1 + extra_edges:
                    gap = ((i - j) * shift) % n_world
                    gap = min(gap, n_world - gap)
                    if gap < hw * 0.5:
                        pairs.add((min(i, j), max(i, j)))
    pairs |= {(min(i, j), max(i, j)) for i, j in extra_pairs}
    graph = KeyframeGraph(Q_conf=1.5)
    for i, j in sorted(pairs, key=lambda p: (p[1], p[0])):
        m_i2j, ok_j = _lookup(pid, inv_perm, i, j, shift, n_world)
        m_j2i, ok_i = _lookup(pid, inv_perm, j, i, shift, n_world)
        ok_j &= torch.rand(hw, generator=g) >= invalid_frac
        ok_i &= torch.rand(hw, generator=g) >= invalid_frac
        Q_j = torch.sqrt(quality[i][m_i2j] * quality[j])
        Q_i = torch.sqrt(quality[j][m_j2i] * quality[i])
        graph.add(ii=[i], jj=[j], matches=PairMatches(
            idx_i2j=m_i2j[None], valid_j=ok_j[None], Q_j=Q_j[None].float(),
            idx_j2i=m_j2i[None], valid_i=ok_i[None], Q_i=Q_i[None].float()))
    return SyntheticGraph(poses_gt=poses.to(dtype), points=points.to(dtype), conf=conf.to(dtype), graph=graph,
                          intrinsics=None)


def _lookup(pid: torch.Tensor, inv_perm: torch.Tensor, i: int, j: int, shift: int, n_world: int
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """For every pixel of ``j`` the pixel of ``i`` seeing the same world point (0 and False where none)."""
    hw = pid.shape[1]
    w = (pid[j] - i * shift) % n_world  # position in i's window
    ok = w < hw
    m = inv_perm[i][torch.where(ok, w, torch.zeros_like(w))]
    return torch.where(ok, m, torch.zeros_like(m)), ok


def rectified_graph(*, n_keyframes: int = 5, width: int = 32, height: int = 30, seed: int = 0,
                    dtype: torch.dtype = torch.float64) -> SyntheticGraph:
    """Calibrated graph with exact integer-pixel correspondences (see the module docstring).

    Edges: the chain ``(i, i + 1)`` and ``(0, 2)``, ``(1, 3)``, ... (``(i, i + 2)``); every edge owns
    ``height // n_edges`` rows. Camera centres ``(x_i, 0, 0)``, scales random in [0.7, 1.4]; the stored pointmaps
    carry an x/y offset off their pixel rays (the solver keeps only their depth).
    """
    g = torch.Generator().manual_seed(seed)
    K = Intrinsics(fx=30.0, fy=31.0, cx=(width - 1) / 2 + 0.3, cy=(height - 1) / 2 - 0.2, width=width, height=height)
    x = torch.cumsum(0.3 + 0.3 * torch.rand(n_keyframes, generator=g, dtype=torch.float64), 0)
    x = x - x[0]
    s = 0.7 + 0.7 * torch.rand(n_keyframes, generator=g, dtype=torch.float64)
    poses = sim3.identity(n_keyframes, dtype=torch.float64)
    poses[:, 0] = x
    poses[:, 7] = s
    pairs = [(i, i + 1) for i in range(n_keyframes - 1)] + [(i, i + 2) for i in range(n_keyframes - 2)]
    rows_per = height // len(pairs)
    if rows_per < 1:
        raise ValueError(f"rectified_graph: {len(pairs)} edges need at least that many rows, got height={height}")
    hw = width * height
    depth = torch.full((n_keyframes, height, width), 3.0, dtype=torch.float64)
    matches = []
    for e, (i, j) in enumerate(pairs):
        rows = torch.arange(e * rows_per, (e + 1) * rows_per)
        b = float(x[j] - x[i])  # > 0
        d = 1 + (e % 3)  # disparity in pixels: u_i = u_j + d
        depth[j, rows] = K.fx * b / (d * float(s[j]))
        depth[i, rows] = K.fx * b / (d * float(s[i]))
        matches.append((i, j, rows, d))
    rays = camera_rays(K, dtype=torch.float64)  # [H, W, 3], z = 1
    points = depth[..., None] * rays[None]
    points[..., :2] += 0.05 * torch.randn(n_keyframes, height, width, 2, generator=g, dtype=torch.float64)
    points = points.reshape(n_keyframes, hw, 3)
    conf = torch.full((n_keyframes, hw), 3.0, dtype=torch.float64)
    graph = KeyframeGraph(Q_conf=1.5)
    lin = torch.arange(hw).reshape(height, width)
    for i, j, rows, d in matches:
        idx_i2j = torch.zeros(height, width, dtype=torch.long)
        ok_j = torch.zeros(height, width, dtype=torch.bool)
        idx_j2i = torch.zeros(height, width, dtype=torch.long)
        ok_i = torch.zeros(height, width, dtype=torch.bool)
        for r in rows.tolist():
            idx_i2j[r, : width - d] = lin[r, d:]
            ok_j[r, : width - d] = True
            idx_j2i[r, d:] = lin[r, : width - d]
            ok_i[r, d:] = True
        Q = 2.0 + torch.rand(2, hw, generator=g)
        graph.add(ii=[i], jj=[j], matches=PairMatches(
            idx_i2j=idx_i2j.reshape(1, -1), valid_j=ok_j.reshape(1, -1), Q_j=Q[:1],
            idx_j2i=idx_j2i.reshape(1, -1), valid_i=ok_i.reshape(1, -1), Q_i=Q[1:]))
    return SyntheticGraph(poses_gt=poses.to(dtype), points=points.to(dtype), conf=conf.to(dtype), graph=graph,
                          intrinsics=K)
