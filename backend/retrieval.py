"""Loop-closure retrieval without a trained retrieval head: pooled, whitened encoder tokens, cosine top-k.

MASt3R-SLAM scores keyframes with ASMK over a trained projector and codebook (mast3r_slam.md §8). Without those we
describe a keyframe by the mean of its local features (the frozen encoder's patch tokens, ``[P, D]``), centred and
whitened with statistics of every token seen so far:

    g_i = mean_p f_ip,   mu, Sigma = running mean / covariance of all tokens,
    W = (Sigma + shrinkage · mean_eig · I)^(-1/2),   d_i = W (g_i - mu) / |W (g_i - mu)|.

Whitening removes the directions every image shares (the token mean and its dominant variance) so that cosine
similarity reflects what differs between places. Because ``mu`` and ``Sigma`` keep evolving, descriptors are
recomputed from the stored pooled means at each query (cheap: ``n_keyframes x D``). Candidates need a score above
``min_score``; the match-fraction test on the edge remains the real safeguard (§8, Online3R note).

Memory per keyframe: ``D`` float64 numbers (8 KiB for ViT-L tokens, D = 1024); plus one ``D x D`` covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from backend.config import RetrievalConfig
from backend.errors import BackendError


@dataclass(frozen=True)
class RetrievalHit:
    """One retrieved keyframe."""

    kf_id: int
    """Keyframe id."""
    score: float
    """Cosine similarity of the whitened descriptors, in [-1, 1]."""


class RetrievalIndex:
    """Global descriptors of keyframes and a cosine top-k query (see the module docstring)."""

    def __init__(self, *, config: RetrievalConfig | None = None) -> None:
        self.config = config or RetrievalConfig()
        self._ids: list[int] = []
        self._pooled: list[torch.Tensor] = []
        self._dim: int | None = None
        self._n = 0
        self._sum: torch.Tensor | None = None
        self._outer: torch.Tensor | None = None
        self._W: torch.Tensor | None = None
        self._mu: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def ids(self) -> list[int]:
        """Keyframe ids in the index, in insertion order."""
        return list(self._ids)

    def _tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        t = tokens.detach()
        if t.dim() == 3 and t.shape[0] == 1:
            t = t[0]
        if t.dim() != 2 or t.shape[0] < 1:
            raise BackendError(f"retrieval: tokens must be [P, D] (or [1, P, D]), got {tuple(tokens.shape)}")
        if self._dim is not None and t.shape[1] != self._dim:
            raise BackendError(f"retrieval: tokens have dimension {t.shape[1]}, the index holds {self._dim}; "
                               "use the same encoder for every keyframe")
        t = t.to("cpu", torch.float64)
        if not bool(torch.isfinite(t).all()):
            raise BackendError("retrieval: tokens contain NaN or inf")
        return t / t.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def add(self, kf_id: int, tokens: torch.Tensor) -> None:
        """Insert keyframe ``kf_id`` described by its local features ``tokens [P, D]``."""
        if kf_id in self._ids:
            raise BackendError(f"retrieval: keyframe {kf_id} is already in the index")
        t = self._tokens(tokens)
        self._dim = int(t.shape[1])
        if self._sum is None:
            self._sum = torch.zeros(self._dim, dtype=torch.float64)
            self._outer = torch.zeros(self._dim, self._dim, dtype=torch.float64)
        assert self._outer is not None
        self._sum += t.sum(0)
        self._outer += t.T @ t
        self._n += int(t.shape[0])
        self._ids.append(int(kf_id))
        self._pooled.append(t.mean(0))
        self._W = None

    def remove(self, kf_id: int) -> None:
        """Drop keyframe ``kf_id`` from the candidates (its tokens stay in the whitening statistics)."""
        if kf_id in self._ids:
            k = self._ids.index(kf_id)
            del self._ids[k]
            del self._pooled[k]

    def _whitening(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._W is None:
            assert self._sum is not None and self._outer is not None
            mu = self._sum / self._n
            cov = self._outer / self._n - torch.outer(mu, mu)
            evals, evecs = torch.linalg.eigh(cov)
            evals = evals.clamp_min(0.0)
            reg = self.config.shrinkage * float(evals.mean()) + 1e-12
            self._W = evecs @ torch.diag((evals + reg).rsqrt()) @ evecs.T
            self._mu = mu
        assert self._mu is not None
        return self._W, self._mu

    def describe(self, tokens: torch.Tensor) -> torch.Tensor:
        """Whitened unit descriptor ``[D]`` of ``tokens [P, D]`` under the current statistics."""
        if not self._ids and self._sum is None:
            raise BackendError("retrieval: the index is empty; add a keyframe before describing")
        return self._describe_pooled(self._tokens(tokens).mean(0)[None])[0]

    def _describe_pooled(self, pooled: torch.Tensor) -> torch.Tensor:
        W, mu = self._whitening()
        d = (pooled - mu) @ W
        return d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def scores(self, tokens: torch.Tensor) -> dict[int, float]:
        """Cosine score of the query against every indexed keyframe."""
        if not self._ids:
            return {}
        q = self._tokens(tokens).mean(0)[None]
        d = self._describe_pooled(torch.cat([q, torch.stack(self._pooled)]))
        s = d[1:] @ d[0]
        return {kf: float(v) for kf, v in zip(self._ids, s.tolist(), strict=True)}

    def query(self, tokens: torch.Tensor, *, k: int | None = None, exclude: set[int] | None = None,
              min_score: float | None = None) -> list[RetrievalHit]:
        """The best ``k`` keyframes (default ``config.k``) scoring above ``min_score``, best first.

        ``exclude`` lists keyframe ids that may not be returned.
        """
        k = self.config.k if k is None else int(k)
        thr = self.config.min_score if min_score is None else float(min_score)
        if k < 1:
            return []
        ex = exclude or set()
        hits = [RetrievalHit(kf, s) for kf, s in self.scores(tokens).items() if kf not in ex and s > thr]
        hits.sort(key=lambda h: (-h.score, h.kf_id))
        return hits[:k]

    def memory_bytes(self) -> int:
        """Bytes held (pooled descriptors and whitening statistics)."""
        n = sum(p.numel() for p in self._pooled) * 8
        if self._outer is not None:
            n += self._outer.numel() * 8 * (2 if self._W is not None else 1)
        return n
