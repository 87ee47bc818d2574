"""Retrieval: pooled whitened tokens, cosine top-k with threshold."""

from __future__ import annotations

import pytest
import torch

from backend.config import RetrievalConfig
from backend.errors import BackendError
from backend.retrieval import RetrievalIndex


def _place(seed: int, *, n: int = 60, d: int = 32, common: torch.Tensor | None = None) -> torch.Tensor:
    """Tokens of a 'place': a place-specific direction plus noise plus a component every image shares."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(d, generator=g)
    return base + 0.8 * torch.randn(n, d, generator=g) + (common if common is not None else 0)


def test_revisited_place_is_found_despite_a_shared_component():
    common = 5 * torch.randn(32, generator=torch.Generator().manual_seed(99))
    idx = RetrievalIndex(config=RetrievalConfig(k=3, min_score=0.3))
    for p in range(8):
        idx.add(p, _place(p, common=common))
    g = torch.Generator().manual_seed(123)
    query = _place(5, common=common) + 0.8 * torch.randn(60, 32, generator=g)
    hits = idx.query(query)
    assert hits and hits[0].kf_id == 5
    assert hits[0].score > 0.6
    assert all(h.score > 0.3 for h in hits)
    assert [h.score for h in hits] == sorted((h.score for h in hits), reverse=True)
    # Without whitening the shared component would make every place look alike.
    raw = torch.stack([_place(p, common=common).mean(0) for p in range(8)])
    raw = raw / raw.norm(dim=1, keepdim=True)
    assert float((raw @ raw.T).min()) > 0.5


def test_exclusion_threshold_and_k():
    idx = RetrievalIndex(config=RetrievalConfig(k=2, min_score=0.0))
    for p in range(5):
        idx.add(p, _place(p))
    q = _place(3)
    assert idx.query(q)[0].kf_id == 3
    assert all(h.kf_id != 3 for h in idx.query(q, exclude={3}))
    assert len(idx.query(q)) <= 2
    assert idx.query(q, min_score=0.999) == [] or idx.query(q, min_score=0.999)[0].kf_id == 3
    assert idx.query(q, k=0) == []
    idx.remove(3)
    assert 3 not in idx.ids and all(h.kf_id != 3 for h in idx.query(q))


def test_bad_tokens_raise():
    idx = RetrievalIndex()
    with pytest.raises(BackendError, match=r"\[P, D\]"):
        idx.add(0, torch.zeros(4))
    idx.add(0, torch.randn(5, 8))
    with pytest.raises(BackendError, match="dimension"):
        idx.add(1, torch.randn(5, 9))
    with pytest.raises(BackendError, match="already"):
        idx.add(0, torch.randn(5, 8))
    with pytest.raises(BackendError, match="NaN"):
        idx.add(2, torch.full((5, 8), float("nan")))
    assert RetrievalIndex().query(torch.randn(3, 8)) == []
    assert idx.memory_bytes() > 0
