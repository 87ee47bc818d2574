"""The keyframe graph: undirected edges between keyframes with correspondences frozen at creation.

An edge ``(i, j)`` holds, for every pixel ``k`` of keyframe ``j``, the pixel ``idx_i2j[k]`` of keyframe ``i`` that
matches it, whether that match is valid and its quality ``Q``; and the same from ``i``'s side (``idx_j2i``). Pixel
indices are linear, ``n = u + W·v`` (mast3r_slam.md §0). Only the correspondences are frozen: the optimiser reads the
keyframes' current pointmaps and poses every time (§7.1, §12.15).

Memory: see :class:`KeyframeGraph` (only usable correspondences are kept, at most as many per directed edge as
the solve uses, 8 bytes each up to 32768 pixels per keyframe, 12 above).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from backend.errors import BackendError


@dataclass(frozen=True)
class PairMatches:
    """Bidirectional dense correspondences for ``B`` keyframe pairs ``(i_b, j_b)`` (all ``H·W`` pixels).

    ``idx_i2j[b, k]`` is the pixel of keyframe ``i`` matched to pixel ``k`` of keyframe ``j``; ``valid_j`` says
    whether that match passed the matcher's tests; ``Q_j`` is its quality ``sqrt(Q_ii[idx] · Q_ji)``. The ``*_j2i``
    fields are the same seen from keyframe ``i``.
    """

    idx_i2j: torch.Tensor
    """``[B, HW]`` integer pixel indices into keyframe ``i``."""
    valid_j: torch.Tensor
    """``[B, HW]`` bool, match validity per pixel of ``j``."""
    Q_j: torch.Tensor
    """``[B, HW]`` float, match quality per pixel of ``j``."""
    idx_j2i: torch.Tensor
    """``[B, HW]`` integer pixel indices into keyframe ``j``."""
    valid_i: torch.Tensor
    """``[B, HW]`` bool, match validity per pixel of ``i``."""
    Q_i: torch.Tensor
    """``[B, HW]`` float, match quality per pixel of ``i``."""

    def __post_init__(self) -> None:
        shape = self.idx_i2j.shape
        if len(shape) != 2:
            raise BackendError(f"PairMatches: idx_i2j must be [B, HW], got {tuple(shape)}")
        for name in ("valid_j", "Q_j", "idx_j2i", "valid_i", "Q_i"):
            if getattr(self, name).shape != shape:
                raise BackendError(f"PairMatches: {name} has shape {tuple(getattr(self, name).shape)}, "
                                   f"expected {tuple(shape)} like idx_i2j")

    @property
    def n_pairs(self) -> int:
        """Number of pairs ``B``."""
        return int(self.idx_i2j.shape[0])

    def match_fractions(self, *, Q_conf: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Fractions ``([B], [B])`` of pixels of ``i`` and of ``j`` with a valid match of quality above ``Q_conf``."""
        frac_i = (self.valid_i & (self.Q_i > Q_conf)).float().mean(dim=1)
        frac_j = (self.valid_j & (self.Q_j > Q_conf)).float().mean(dim=1)
        return frac_i, frac_j

    def select(self, mask: torch.Tensor) -> PairMatches:
        """The pairs where ``mask [B]`` (bool) is True."""
        return PairMatches(*(getattr(self, f)[mask] for f in
                             ("idx_i2j", "valid_j", "Q_j", "idx_j2i", "valid_i", "Q_i")))


def accept_edges(*, ii: torch.Tensor, jj: torch.Tensor, matches: PairMatches, min_match_frac: float,
                 Q_conf: float, n_consec: int = 1) -> torch.Tensor:
    """Which candidate edges ``(ii[b], jj[b])`` pass the bidirectional match-fraction test (mast3r_slam.md §7.1).

    An edge passes if ``min(frac_i, frac_j) >= min_match_frac``; an edge between keyframes at most ``n_consec`` ids
    apart (``0 < |jj - ii| <= n_consec``) always passes. Returns ``[B]`` bool.
    """
    frac_i, frac_j = matches.match_fractions(Q_conf=Q_conf)
    ok = torch.minimum(frac_i, frac_j) >= min_match_frac
    gap = (jj - ii).abs()
    consecutive = (gap > 0) & (gap <= n_consec)
    return ok | consecutive


@dataclass(frozen=True)
class Correspondences:
    """The usable correspondences of all edges in both directions, flattened.

    Directed edge ``e`` predicts pixels of keyframe ``jj[e]`` into keyframe ``ii[e]``; its correspondences are the
    slice ``offsets[e]:offsets[e + 1]`` of ``k`` (pixel of ``jj[e]``), ``m`` (matched pixel of ``ii[e]``) and ``q``
    (match quality). Directed edges ``e`` and ``e + E/2`` are the two directions of one undirected edge.
    """

    ii: torch.Tensor
    """``[E]`` long, measured keyframe id per directed edge."""
    jj: torch.Tensor
    """``[E]`` long, predicting keyframe id per directed edge."""
    offsets: torch.Tensor
    """``[E + 1]`` long, start of each directed edge's correspondences."""
    k: torch.Tensor
    """``[M]`` int32, pixel of ``jj`` (linear index)."""
    m: torch.Tensor
    """``[M]`` int32, pixel of ``ii`` (linear index)."""
    q: torch.Tensor
    """``[M]`` float32, match quality."""
    cache: dict[Any, Any] = field(default_factory=dict, compare=False, repr=False)
    """Derived index tensors (the solver's padded row layout), built once per object and reused by every solve
    on these correspondences; the graph hands out the same object until an edge is added or removed."""

    @property
    def n_edges(self) -> int:
        """Number of directed edges ``E``."""
        return int(self.ii.shape[0])

    def edge_of(self) -> torch.Tensor:
        """``[M]`` long, the directed edge of every correspondence."""
        counts = self.offsets[1:] - self.offsets[:-1]
        return torch.repeat_interleave(torch.arange(self.n_edges), counts)


@dataclass(frozen=True)
class _Edge:
    i: int
    j: int
    k_j: torch.Tensor  # pixels of j (predicted into i)
    m_j: torch.Tensor  # their matches in i
    q_j: torch.Tensor
    k_i: torch.Tensor  # pixels of i (predicted into j)
    m_i: torch.Tensor  # their matches in j
    q_i: torch.Tensor

    def nbytes(self) -> int:
        return sum(t.element_size() * t.numel() for t in (self.k_j, self.m_j, self.q_j, self.k_i, self.m_i, self.q_i))


def index_dtype(hw: int) -> torch.dtype:
    """The smallest integer type that holds every linear pixel index of a keyframe of ``hw`` pixels (int16 up to
    32768 pixels, e.g. 128x96 and 224x144; int32 above, e.g. 512x384)."""
    return torch.int16 if hw <= 2**15 else torch.int32


def _compact(idx: torch.Tensor, valid: torch.Tensor, quality: torch.Tensor, Q_conf: float, keep_per_edge: int | None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    keep = valid & (quality > Q_conf)
    k = torch.nonzero(keep).reshape(-1)
    if keep_per_edge is not None:  # the very stride correspondences(max_per_edge=keep_per_edge) takes
        k = k[:: max(1, -(-int(k.numel()) // keep_per_edge))]
    dt = index_dtype(int(idx.shape[0]))
    return k.to(dt), idx[k].to(dt), quality[k].to(torch.float32)


class KeyframeGraph:
    """Undirected keyframe edges with frozen correspondences; grows without a preallocated cap.

    Only the correspondences that can ever be used are kept: valid matches with quality above ``Q_conf`` (the
    solver's gate, fixed at edge creation like the matches themselves), and with ``keep_per_edge`` (the solve's
    ``solver.max_pixels_per_edge``, 1024 on a CPU) only the evenly strided ones the solve takes: at most that many per
    directed edge, exactly the subset ``correspondences(max_per_edge=keep_per_edge)`` would pick from all of them.
    Pixel indices are int16 up to 32768 pixels per keyframe (:func:`index_dtype`), int32 above; qualities float32.
    Memory per edge is ``(2 x index bytes + 4) x`` the kept correspondences of both directions: with the CPU cap at
    most 16 KiB (128x96) or 24 KiB (512x384); without a cap ``8 bytes x`` usable pixels at 128x96 (at most 192 KiB)
    and ``12 bytes x`` at 512x384 (at most 4.5 MiB). The flattened view used by the solver (int32) adds as much
    again while cached.
    """

    def __init__(self, *, Q_conf: float = 1.5, keep_per_edge: int | None = None) -> None:
        if keep_per_edge is not None and keep_per_edge < 1:
            raise BackendError(f"keep_per_edge must be >= 1 or None (all), got {keep_per_edge}")
        self.Q_conf = float(Q_conf)
        self.keep_per_edge = keep_per_edge
        """Correspondences kept per directed edge (None: every usable one)."""
        self._edges: list[_Edge] = []
        self._flat: tuple[int | None, Correspondences] | None = None
        self._hw: int | None = None

    def __len__(self) -> int:
        return len(self._edges)

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Undirected edges ``(i, j)`` in insertion order."""
        return [(e.i, e.j) for e in self._edges]

    @property
    def n_pixels(self) -> int | None:
        """Pixels per keyframe ``H·W`` (None before the first edge)."""
        return self._hw

    def has_edge(self, i: int, j: int) -> bool:
        """Whether ``(i, j)`` or ``(j, i)`` is already an edge."""
        return any({e.i, e.j} == {i, j} for e in self._edges)

    def neighbours(self, kf: int) -> list[int]:
        """Keyframes sharing an edge with ``kf``, sorted."""
        return sorted({e.j if e.i == kf else e.i for e in self._edges if kf in (e.i, e.j)})

    def keyframes(self) -> list[int]:
        """Sorted ids of every keyframe touched by an edge."""
        return sorted({e.i for e in self._edges} | {e.j for e in self._edges})

    def add(self, *, ii: list[int] | torch.Tensor, jj: list[int] | torch.Tensor, matches: PairMatches) -> None:
        """Append edges ``(ii[b], jj[b])`` with their correspondences (stored compactly, on the CPU)."""
        ii_l = [int(v) for v in ii]
        jj_l = [int(v) for v in jj]
        if len(ii_l) != len(jj_l) or len(ii_l) != matches.n_pairs:
            raise BackendError(f"KeyframeGraph.add: {len(ii_l)} ii, {len(jj_l)} jj and {matches.n_pairs} matches "
                               "must have the same length")
        if any(a == b for a, b in zip(ii_l, jj_l, strict=True)):
            raise BackendError("KeyframeGraph.add: an edge must join two different keyframes")
        if not ii_l:
            return
        hw = int(matches.idx_i2j.shape[1])
        if self._hw is not None and hw != self._hw:
            raise BackendError(f"KeyframeGraph.add: matches have {hw} pixels, the graph has {self._hw}; "
                               "all keyframes must share one image size")
        for name in ("idx_i2j", "idx_j2i"):
            t = getattr(matches, name)
            if t.numel() and (int(t.min()) < 0 or int(t.max()) >= hw):
                raise BackendError(f"KeyframeGraph.add: {name} holds pixel indices outside [0, {hw})")
        self._hw = hw
        cpu = {f: getattr(matches, f).to("cpu") for f in ("idx_i2j", "valid_j", "Q_j", "idx_j2i", "valid_i", "Q_i")}
        for b, (i, j) in enumerate(zip(ii_l, jj_l, strict=True)):
            k_j, m_j, q_j = _compact(cpu["idx_i2j"][b], cpu["valid_j"][b].bool(), cpu["Q_j"][b], self.Q_conf,
                                     self.keep_per_edge)
            k_i, m_i, q_i = _compact(cpu["idx_j2i"][b], cpu["valid_i"][b].bool(), cpu["Q_i"][b], self.Q_conf,
                                     self.keep_per_edge)
            self._edges.append(_Edge(i, j, k_j, m_j, q_j, k_i, m_i, q_i))
        self._flat = None

    def remove_keyframe(self, kf: int) -> int:
        """Drop every edge touching ``kf`` (e.g. a relocalisation that failed); returns how many were removed."""
        n = len(self._edges)
        self._edges = [e for e in self._edges if kf not in (e.i, e.j)]
        if len(self._edges) != n:
            self._flat = None
        return n - len(self._edges)

    def correspondences(self, *, max_per_edge: int | None = None) -> Correspondences:
        """Both directions of every edge, flattened (cached until the graph changes).

        ``max_per_edge`` keeps at most that many correspondences per directed edge, evenly strided (None: all), of
        those stored (with ``keep_per_edge`` equal to it, the same as striding all usable ones; with a larger one, or
        None, a stride of the stored subset).
        """
        if not self._edges:
            raise BackendError("KeyframeGraph.correspondences: the graph has no edges yet")
        if max_per_edge is not None and max_per_edge < 1:
            raise BackendError(f"max_per_edge must be >= 1 or None, got {max_per_edge}")
        if self._flat is None or self._flat[0] != max_per_edge:
            es = self._edges
            ii = [e.i for e in es] + [e.j for e in es]
            jj = [e.j for e in es] + [e.i for e in es]
            ks = [e.k_j for e in es] + [e.k_i for e in es]
            ms = [e.m_j for e in es] + [e.m_i for e in es]
            qs = [e.q_j for e in es] + [e.q_i for e in es]
            if max_per_edge is not None:
                strides = [max(1, -(-int(k.numel()) // max_per_edge)) for k in ks]
                ks = [k[::s] for k, s in zip(ks, strides, strict=True)]
                ms = [m[::s] for m, s in zip(ms, strides, strict=True)]
                qs = [q[::s] for q, s in zip(qs, strides, strict=True)]
            counts = torch.tensor([0] + [int(k.numel()) for k in ks], dtype=torch.long)
            self._flat = (max_per_edge, Correspondences(
                ii=torch.tensor(ii, dtype=torch.long), jj=torch.tensor(jj, dtype=torch.long),
                offsets=torch.cumsum(counts, 0), k=torch.cat(ks).to(torch.int32), m=torch.cat(ms).to(torch.int32),
                q=torch.cat(qs)))
        return self._flat[1]

    def memory_bytes(self) -> int:
        """Bytes held by the stored correspondences (not counting the cached flattened view)."""
        return sum(e.nbytes() for e in self._edges)
