"""Which keyframes a windowed backend solve optimises, and the sub-problem it solves.

A solve over every keyframe costs time proportional to the map (``bench/backend.py``: hundreds of milliseconds at
100 keyframes on one core), so a long run falls behind. The windowed solve (``SolverConfig.window``) optimises

* the ``window`` most recent keyframes of the graph (largest ids), and
* the old keyframes that an edge added since the last solve joins (a loop closure or another retrieved link to a
  keyframe outside the recent ones),

and keeps every other keyframe that shares an edge with those as a *fixed* pose: its correspondences are part of
the problem (they tie the window to the rest of the map and fix the gauge), its pose is not changed. The graph's
``n_fixed`` first keyframes stay fixed wherever they are (the gauge of the whole map). The sub-problem renumbers
its keyframes ``0 .. m-1`` (:class:`WindowPlan` ``ids``), so a solve reads and copies only their pointmaps.

Pure planning and slicing (no solve here): :func:`plan_window` picks the keyframes and edges, :func:`select_edges`
cuts those edges' correspondences out of the graph's flattened ones.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch

from backend.graph import Correspondences


@dataclass(frozen=True)
class WindowPlan:
    """One windowed solve: its keyframes (global ids), which of them move, and which edges it uses."""

    ids: list[int]
    """Sorted global ids of the sub-problem's keyframes; position ``p`` is keyframe ``ids[p]`` in the sub-problem."""
    free: list[int]
    """Global ids optimised (the recent window and the loop keyframes, minus the gauge)."""
    fixed: list[int]
    """Global ids held fixed (outside the window with an edge into it, and the gauge keyframes)."""
    edges: torch.Tensor
    """``[E_w]`` long, directed edge indices into the graph's :class:`Correspondences` (both directions of every
    undirected edge with an optimised end: forward ones first, then their reverses, as the graph orders them)."""
    loop_edges: list[tuple[int, int]]
    """New undirected edges ``(i, j)`` (``i < j``) with an end outside the recent window: the loop closures that
    call for a loop pass (``backend/pose_graph.py``)."""

    def local(self, ids: Iterable[int]) -> list[int]:
        """Positions in the sub-problem of global ids (each must be in :attr:`ids`)."""
        pos = {k: p for p, k in enumerate(self.ids)}
        return [pos[int(k)] for k in ids]


def plan_window(*, corr: Correspondences, window: int | None, new_edges: Sequence[tuple[int, int]],
                n_fixed: int = 1) -> WindowPlan | None:
    """The windowed solve of the graph whose flattened correspondences are ``corr``, or None when the whole graph
    is solved (``window`` None, or the graph has at most ``window`` keyframes).

    ``new_edges``: undirected edges added since the last solve; an end of one that lies outside the recent window
    is optimised too. ``n_fixed``: the graph's smallest ids that stay fixed (the gauge).
    """
    if window is None or corr.n_edges == 0:
        return None
    nodes = torch.unique(torch.cat([corr.ii, corr.jj]))
    if int(nodes.numel()) <= window:
        return None
    node_list = nodes.tolist()
    recent = set(node_list[-window:])
    gauge = set(node_list[:n_fixed])
    loops = sorted({(min(a, b), max(a, b)) for a, b in new_edges if a not in recent or b not in recent})
    active = (recent | {k for e in loops for k in e}) - gauge
    n_und = corr.n_edges // 2
    ii, jj = corr.ii[:n_und], corr.jj[:n_und]
    act = torch.zeros(int(nodes.max()) + 1, dtype=torch.bool)
    act[torch.tensor(sorted(active), dtype=torch.long)] = True
    und = torch.nonzero(act[ii] | act[jj]).reshape(-1)
    edges = torch.cat([und, und + n_und])
    touched = set(torch.unique(torch.cat([ii[und], jj[und]])).tolist()) if und.numel() else set()
    ids = sorted(touched | active)
    free = [k for k in ids if k in active]
    fixed = [k for k in ids if k not in active]
    if not fixed:  # the window shares no edge with the rest (a separate component): its first keyframe fixes it
        fixed, free = free[:1], free[1:]
    return WindowPlan(ids=ids, free=free, fixed=fixed, edges=edges, loop_edges=loops)


def select_edges(corr: Correspondences, edges: torch.Tensor, *, ids: Sequence[int]) -> Correspondences:
    """The directed edges ``edges`` of ``corr`` with their correspondences, keyframe ids renumbered to positions in
    ``ids`` (sorted global ids covering every end of those edges). Costs time and memory proportional to the
    selected correspondences only."""
    counts = corr.offsets[1:] - corr.offsets[:-1]
    sel_counts = counts[edges]
    offsets = torch.zeros(edges.numel() + 1, dtype=torch.long)
    torch.cumsum(sel_counts, 0, out=offsets[1:])
    total = int(offsets[-1])
    shift = torch.repeat_interleave(corr.offsets[:-1][edges] - offsets[:-1], sel_counts, output_size=total)
    src = torch.arange(total, dtype=torch.long) + shift
    id_map = torch.full((int(max(ids)) + 1,), -1, dtype=torch.long)
    id_map[torch.tensor(list(ids), dtype=torch.long)] = torch.arange(len(ids))
    ii, jj = id_map[corr.ii[edges]], id_map[corr.jj[edges]]
    if bool((ii < 0).any()) or bool((jj < 0).any()):
        raise ValueError("select_edges: an edge joins a keyframe missing from ids")
    return Correspondences(ii=ii, jj=jj, offsets=offsets, k=corr.k[src], m=corr.m[src], q=corr.q[src])
