"""Keyframe graph: edge acceptance, compact frozen correspondences, removal, memory."""

from __future__ import annotations

import pytest
import torch

from backend.errors import BackendError
from backend.graph import KeyframeGraph, PairMatches, accept_edges


def _matches(b: int, hw: int, *, frac_i: float, frac_j: float, q: float = 2.0, seed: int = 0) -> PairMatches:
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, hw, (b, hw), generator=g)
    vj = torch.arange(hw)[None].expand(b, hw) < int(frac_j * hw)
    vi = torch.arange(hw)[None].expand(b, hw) < int(frac_i * hw)
    Q = torch.full((b, hw), q)
    return PairMatches(idx_i2j=idx, valid_j=vj, Q_j=Q, idx_j2i=idx.flip(1), valid_i=vi, Q_i=Q.clone())


def test_match_fraction_needs_both_directions():
    m = PairMatches(*(torch.cat([getattr(_matches(1, 100, frac_i=fi, frac_j=fj), f) for fi, fj in
                                 [(0.5, 0.5), (0.5, 0.05), (0.05, 0.5), (0.05, 0.05)]])
                      for f in ("idx_i2j", "valid_j", "Q_j", "idx_j2i", "valid_i", "Q_i")))
    ok = accept_edges(ii=torch.tensor([0, 0, 0, 4]), jj=torch.tensor([5, 5, 5, 5]), matches=m, min_match_frac=0.1,
                      Q_conf=1.5)
    # The consecutive edge (4, 5) passes although both fractions are too low.
    assert ok.tolist() == [True, False, False, True]
    strict = accept_edges(ii=torch.tensor([0, 0, 0, 4]), jj=torch.tensor([5, 5, 5, 5]), matches=m,
                          min_match_frac=0.1, Q_conf=1.5, n_consec=0)
    assert strict.tolist() == [True, False, False, False]


def test_quality_gate_counts_in_match_fraction():
    m = _matches(1, 100, frac_i=0.5, frac_j=0.5, q=1.4)
    fi, fj = m.match_fractions(Q_conf=1.5)
    assert float(fi) == 0.0 and float(fj) == 0.0
    fi, fj = m.match_fractions(Q_conf=1.0)
    assert float(fi) == pytest.approx(0.5) and float(fj) == pytest.approx(0.5)


def test_graph_keeps_only_usable_correspondences_frozen():
    hw = 50
    m = _matches(2, hw, frac_i=0.4, frac_j=0.6)
    m.Q_j[0, :10] = 1.0  # below the gate: dropped
    g = KeyframeGraph(Q_conf=1.5)
    g.add(ii=[0, 1], jj=[2, 2], matches=m)
    c = g.correspondences()
    assert c.ii.tolist() == [0, 1, 2, 2] and c.jj.tolist() == [2, 2, 0, 1]
    counts = (c.offsets[1:] - c.offsets[:-1]).tolist()
    assert counts == [20, 30, 20, 20]
    # Direction (0 <- 2): pixels of 2 and their matches in 0.
    assert c.k[:20].tolist() == list(range(10, 30))
    assert c.m[:20].tolist() == m.idx_i2j[0, 10:30].tolist()
    # Direction (2 <- 0) of the first edge.
    a = int(c.offsets[2])
    assert c.m[a:a + 20].tolist() == m.idx_j2i[0, :20].tolist()
    assert g.memory_bytes() == 8 * sum(counts)  # int16 pixel + int16 match + float32 quality
    assert c.k.dtype == torch.int32 and c.m.dtype == torch.int32  # the solver's view stays int32
    # Mutating the caller's tensors afterwards does not change the graph (frozen at creation).
    m.idx_i2j.zero_()
    assert g.correspondences().m[:20].tolist() == c.m[:20].tolist()
    assert g.neighbours(2) == [0, 1] and g.keyframes() == [0, 1, 2] and g.has_edge(2, 0)


def test_remove_keyframe_and_growth():
    g = KeyframeGraph()
    for j in range(1, 30):
        g.add(ii=[j - 1], jj=[j], matches=_matches(1, 20, frac_i=0.5, frac_j=0.5, seed=j))
    assert len(g) == 29
    assert g.remove_keyframe(29) == 1
    assert len(g) == 28 and g.correspondences().n_edges == 56
    assert g.remove_keyframe(99) == 0


def test_bad_edges_raise():
    g = KeyframeGraph()
    with pytest.raises(BackendError, match="different keyframes"):
        g.add(ii=[1], jj=[1], matches=_matches(1, 10, frac_i=1, frac_j=1))
    with pytest.raises(BackendError, match="same length"):
        g.add(ii=[0, 1], jj=[2], matches=_matches(1, 10, frac_i=1, frac_j=1))
    g.add(ii=[0], jj=[1], matches=_matches(1, 10, frac_i=1, frac_j=1))
    with pytest.raises(BackendError, match="image size"):
        g.add(ii=[1], jj=[2], matches=_matches(1, 12, frac_i=1, frac_j=1))
    bad = _matches(1, 10, frac_i=1, frac_j=1)
    bad.idx_i2j[0, 0] = 10
    with pytest.raises(BackendError, match="outside"):
        g.add(ii=[1], jj=[2], matches=bad)
    with pytest.raises(BackendError, match="shape"):
        PairMatches(idx_i2j=torch.zeros(1, 4, dtype=torch.long), valid_j=torch.zeros(1, 3, dtype=torch.bool),
                    Q_j=torch.zeros(1, 4), idx_j2i=torch.zeros(1, 4, dtype=torch.long),
                    valid_i=torch.zeros(1, 4, dtype=torch.bool), Q_i=torch.zeros(1, 4))
    with pytest.raises(BackendError, match="no edges"):
        KeyframeGraph().correspondences()


def test_graph_subsampling_matches_solver_subsampling():
    from backend.solver import subsample

    g = KeyframeGraph()
    for j in range(1, 6):
        g.add(ii=[j - 1], jj=[j], matches=_matches(1, 300, frac_i=0.3 + 0.1 * j, frac_j=0.9, seed=j))
    full = g.correspondences()
    a = subsample(full, max_per_edge=37)
    b = g.correspondences(max_per_edge=37)
    for f in ("offsets", "k", "m", "q"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert int((b.offsets[1:] - b.offsets[:-1]).max()) <= 37
    assert g.correspondences().k.numel() == full.k.numel()  # the cache follows the requested setting


def test_kept_per_edge_is_exactly_what_the_solve_takes():
    """``keep_per_edge`` stores only the strided subset ``correspondences(max_per_edge=...)`` picks from all usable
    correspondences (the solve's input is unchanged) and bounds the bytes per edge."""
    full, kept = KeyframeGraph(), KeyframeGraph(keep_per_edge=37)
    for j in range(1, 6):
        m = _matches(1, 300, frac_i=0.3 + 0.1 * j, frac_j=0.9, seed=j)
        full.add(ii=[j - 1], jj=[j], matches=m)
        kept.add(ii=[j - 1], jj=[j], matches=m)
    a, b = full.correspondences(max_per_edge=37), kept.correspondences(max_per_edge=37)
    for f in ("ii", "jj", "offsets", "k", "m", "q"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert kept.memory_bytes() <= len(kept) * 2 * 37 * 8 < full.memory_bytes() / 3


@pytest.mark.parametrize(("hw", "index_bytes"), [(128 * 96, 2), (2**15, 2), (2**15 + 1, 4), (512 * 384, 4)])
def test_bytes_per_edge_bounded_by_the_index_type(hw, index_bytes):
    """Pixel indices take 2 bytes up to 32768 pixels per keyframe and 4 above (512x384), and still read back
    exactly (the largest index included)."""
    m = _matches(1, hw, frac_i=1.0, frac_j=1.0)
    m.idx_i2j[0, -1] = hw - 1
    g = KeyframeGraph(keep_per_edge=1024)
    g.add(ii=[0], jj=[1], matches=m)
    c = g.correspondences()
    n = c.k.numel()
    assert n == 2 * -(-hw // -(-hw // 1024))  # both directions, strided down to at most 1024 each
    assert g.memory_bytes() == n * (2 * index_bytes + 4)
    stride = -(-hw // 1024)
    assert c.m[:n // 2].tolist() == m.idx_i2j[0, ::stride].tolist()
    assert int(c.k[n // 2 - 1]) == (n // 2 - 1) * stride
