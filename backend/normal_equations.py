"""The global normal equations of one solve: their sparsity pattern, assembly from edge blocks, and the step.

Keyframe ``i`` of the graph owns the 7 unknowns ``7·v(i) .. 7·v(i) + 6`` (``v`` numbers the free keyframes; the
fixed ones are dropped, mast3r_slam.md §7.3). A directed edge ``(i, j)`` with the local block ``H_loc``, ``g_loc``
(Jacobians w.r.t. the edge's local frame) contributes, with ``A = Adj(T_wi^-1)`` and ``J_i = -J_j``:
``H_jj = H_ii = A^T H_loc A``, ``H_ij = H_ji^T = -A^T H_loc A``, ``g_j = -g_i = A^T g_loc``.

The pattern (:class:`Pattern`) is fixed for a solve: every scalar of the four blocks of every edge has a
precomputed position in the compressed-column (CSC) value array of the ``[7F, 7F]`` matrix, so assembly is one
``index_add_`` per iteration. Solving: dense Cholesky (torch) for small systems, SuperLU in symmetric mode
(minimum-degree ordering of ``H``, diagonal pivots) above; a failed or not clearly positive definite factorisation
gives a zero step (MASt3R-SLAM gives zeros when its Cholesky fails).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from geometry.host import to_numpy

PIVOT_RTOL = 1e-12
"""Sparse path: the factorisation counts as failed (zero step) if a pivot is below this times the largest (a gauge
freedom, e.g. part of the graph not tied to the fixed keyframe, leaves round-off-sized pivots; real problems have
ratios around 1e-4)."""


@dataclass(frozen=True)
class Pattern:
    """Where every edge-block scalar goes (fixed for one solve); ``F`` free keyframes, ``7F`` unknowns."""

    n_var: int
    """Number of free keyframes ``F``."""
    dest: torch.Tensor
    """``[4, E·49]`` long: CSC position of each scalar ``(e, a, b)`` of ``H_ii``, ``H_jj``, ``H_ij`` and of
    ``H_ji^T`` (so that all four receive ``A^T H_loc A`` as it is); ``nnz`` (one past the end) for blocks of fixed
    keyframes."""
    indices: np.ndarray
    """``[nnz]`` int32 CSC row indices."""
    indptr: np.ndarray
    """``[7F + 1]`` int32 CSC column pointers."""
    flat: torch.Tensor
    """``[nnz]`` long, ``row·7F + col`` of each stored value (to densify)."""
    gi: torch.Tensor
    """``[E]`` long, gradient slot of each edge's ``i`` (``F`` = fixed, dropped)."""
    gj: torch.Tensor
    """``[E]`` long, gradient slot of ``j``."""

    @property
    def nnz(self) -> int:
        """Stored values of the matrix."""
        return int(self.indices.shape[0])


def build_pattern(ii: torch.Tensor, jj: torch.Tensor, var_of: torch.Tensor, n_var: int) -> Pattern:
    """Pattern for directed edges ``(ii[e], jj[e])`` with ``var_of[id]`` the free position of a keyframe (-1:
    fixed)."""
    dev = ii.device
    vi = to_numpy(var_of[ii])
    vj = to_numpy(var_of[jj])
    br = np.concatenate([vi, vj, vi, vj])  # block rows of (H_ii, H_jj, H_ij, H_ji)
    bc = np.concatenate([vi, vj, vj, vi])
    keep = (br >= 0) & (bc >= 0)
    a = np.arange(7)
    R = (7 * br[:, None, None] + a[None, :, None] + 0 * a[None, None, :]).reshape(-1)
    C = (7 * bc[:, None, None] + 0 * a[None, :, None] + a[None, None, :]).reshape(-1)
    kept = np.repeat(keep, 49)
    n = 7 * n_var
    key = C[kept].astype(np.int64) * max(n, 1) + R[kept]  # column-major order
    uk = np.sort(key)
    uk = uk[np.concatenate([[True], uk[1:] != uk[:-1]])] if uk.size else uk
    dest = np.full(R.shape[0], uk.shape[0], dtype=np.int64)
    dest[kept] = np.searchsorted(uk, key)
    E = ii.shape[0]
    dest = dest.reshape(4, E, 7, 7)
    dest[3] = dest[3].transpose(0, 2, 1)  # H_ji = -(A^T H_loc A)^T: address it transposed
    dest = dest.reshape(4, E * 49)
    rows, cols = uk % max(n, 1), uk // max(n, 1)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(cols, minlength=n), out=indptr[1:])
    gi = np.where(vi < 0, n_var, vi)
    gj = np.where(vj < 0, n_var, vj)
    return Pattern(n_var=n_var, dest=torch.from_numpy(dest).to(dev), indices=rows.astype(np.int32),
                   indptr=indptr.astype(np.int32), flat=torch.from_numpy(rows * n + cols).to(dev),
                   gi=torch.from_numpy(gi).to(dev), gj=torch.from_numpy(gj).to(dev))


@dataclass(frozen=True)
class System:
    """The normal equations ``H delta = -g`` (float64)."""

    pattern: Pattern
    data: torch.Tensor
    """``[nnz]`` CSC values of ``H``."""
    g: torch.Tensor
    """``[7F]`` gradient."""

    def damped(self, lam: float) -> System:
        """The Marquardt-damped system ``H + lam · diag(H)`` (same gradient)."""
        n = 7 * self.pattern.n_var
        on_diag = self.pattern.flat % (n + 1) == 0  # row·n + col with row == col
        return System(pattern=self.pattern, data=torch.where(on_diag, self.data * (1.0 + lam), self.data), g=self.g)

    def dense(self) -> torch.Tensor:
        """``[7F, 7F]`` ``H``."""
        n = 7 * self.pattern.n_var
        H = torch.zeros(n * n, dtype=torch.float64, device=self.data.device)
        H[self.pattern.flat] = self.data
        return H.view(n, n)


def assemble(pattern: Pattern, adj: torch.Tensor, H_loc: torch.Tensor, g_loc: torch.Tensor) -> System:
    """Global system from local edge blocks ``H_loc [E, 7, 7]``, ``g_loc [E, 7]`` and ``adj [E, 7, 7]`` =
    ``Adj(T_wi^-1)`` of each edge's measuring keyframe (all float64)."""
    if H_loc.device.type == "cpu":  # NumPy's batched 7x7 products are ~10x faster than torch's on strided views
        A = to_numpy(adj)
        At = A.transpose(0, 2, 1)
        Hjj = torch.from_numpy(np.ascontiguousarray(At @ to_numpy(H_loc) @ A))
        gj = torch.from_numpy((At @ to_numpy(g_loc)[..., None])[..., 0])
    else:
        AdjT = adj.transpose(1, 2)
        Hjj = (AdjT @ H_loc @ adj).contiguous()
        gj = (AdjT @ g_loc[..., None])[..., 0]
    flat = Hjj.reshape(-1)
    d = pattern.dest
    data = torch.zeros(pattern.nnz + 1, dtype=torch.float64, device=H_loc.device)
    data.index_add_(0, d[0], flat).index_add_(0, d[1], flat)
    data.index_add_(0, d[2], flat, alpha=-1.0).index_add_(0, d[3], flat, alpha=-1.0)
    gg = torch.zeros(pattern.n_var + 1, 7, dtype=torch.float64, device=H_loc.device)
    gg.index_add_(0, pattern.gj, gj).index_add_(0, pattern.gi, gj, alpha=-1.0)
    return System(pattern=pattern, data=data[:-1], g=gg[:-1].reshape(-1))


def solve_step(system: System, *, dense_max: int) -> torch.Tensor:
    """``delta = -H^-1 g`` in float64; zeros if ``H`` is not (clearly) positive definite.

    Up to ``dense_max`` unknowns: dense Cholesky (torch); above: SuperLU (SciPy) on the CSC matrix.
    """
    g = system.g
    n = g.shape[0]
    if n <= dense_max:
        L, info = torch.linalg.cholesky_ex(system.dense())
        if int(info) != 0:
            return torch.zeros_like(g)
        return -torch.cholesky_solve(g[:, None], L)[:, 0]
    # lazy: scipy.sparse is heavy and only the sparse solve path needs it
    import scipy.sparse
    import scipy.sparse.linalg  # lazy: as above

    p = system.pattern
    S = scipy.sparse.csc_matrix((to_numpy(system.data), p.indices, p.indptr), shape=(n, n))
    try:
        lu = scipy.sparse.linalg.splu(S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                      options={"SymmetricMode": True})
    except RuntimeError:  # exactly singular
        return torch.zeros_like(g)
    piv = lu.U.diagonal()
    if not (piv.size and piv.min() > PIVOT_RTOL * piv.max()):
        return torch.zeros_like(g)
    x = lu.solve(-to_numpy(g))
    if not np.all(np.isfinite(x)):
        return torch.zeros_like(g)
    return torch.from_numpy(x).to(g.device)
