"""The solver's per-iteration pose arithmetic for many poses at once, in NumPy float64.

A global Gauss-Newton iteration needs, besides the heavy per-correspondence work, a few small batched Sim(3)
operations: the relative pose of every edge, the adjoint of every keyframe's inverse pose and the retraction of
every free pose. On ~100 poses, :mod:`geometry.sim3`'s tensor formulas cost about a millisecond each (dozens of
tiny tensor operations); the same formulas on NumPy arrays cost a tenth of that. Conventions are
:mod:`geometry.sim3`'s (poses ``[t, q_xyzw, s]``, tangents ``[tau, omega, sigma]``, left retraction); the tests
check agreement with it to float64 round-off.
"""

from __future__ import annotations

import numpy as np


def rotmats(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[N, 3, 3]`` of unit quaternions ``q [N, 4]`` (xyzw, not renormalised)."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def relative_matrices(T: np.ndarray, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
    """``[E, 4, 4]`` matrices of ``T_ij = T_wi^-1·T_wj`` for poses ``T [N, 8]`` and edges ``(ii[e], jj[e])``.

    ``T_ij`` maps points of ``j``'s camera frame into ``i``'s: ``sR_ij = (s_j/s_i)·R_i^T R_j``,
    ``t_ij = R_i^T (t_j - t_i) / s_i``.
    """
    R = rotmats(T[:, 3:7])
    Ri, Rj = R[ii], R[jj]
    si, sj = T[ii, 7], T[jj, 7]
    M = np.zeros((len(ii), 4, 4))
    RiT = Ri.transpose(0, 2, 1)
    M[:, :3, :3] = (sj / si)[:, None, None] * (RiT @ Rj)
    M[:, :3, 3] = (RiT @ (T[jj, :3] - T[ii, :3])[:, :, None])[:, :, 0] / si[:, None]
    M[:, 3, 3] = 1.0
    return M


def inverse_adjoints(T: np.ndarray) -> np.ndarray:
    """``[N, 7, 7]`` adjoints of the inverse poses, ``Adj(T^-1)`` (as :func:`geometry.sim3.adjoint`).

    ``T^-1 = (R' = R^T, t' = -R^T t / s, s' = 1/s)`` and ``Adj = [[s'R', [t']x R', -t'], [0, R', 0], [0, 0, 1]]``.
    """
    R = rotmats(T[:, 3:7])
    Rt = R.transpose(0, 2, 1)
    s = T[:, 7]
    t = -(Rt @ T[:, :3, None])[:, :, 0] / s[:, None]
    tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
    K = np.zeros((T.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0], K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -tz, ty, tz, -tx, -ty, tx
    A = np.zeros((T.shape[0], 7, 7))
    A[:, :3, :3] = Rt / s[:, None, None]
    A[:, :3, 3:6] = K @ Rt
    A[:, :3, 6] = -t
    A[:, 3:6, 3:6] = Rt
    A[:, 6, 6] = 1.0
    return A


def _expm_algebra(xi: np.ndarray) -> np.ndarray:
    """``[N, 4, 4]`` matrix exponentials of ``[[sigma·I + [omega]x, tau], [0, 0]]`` (scaling and squaring with a
    degree-12 Taylor polynomial: relative error ~1e-16 at any step size)."""
    n = xi.shape[0]
    X = np.zeros((n, 4, 4))
    tau, w, sg = xi[:, :3], xi[:, 3:6], xi[:, 6]
    X[:, 0, 1], X[:, 0, 2], X[:, 1, 0], X[:, 1, 2], X[:, 2, 0], X[:, 2, 1] = -w[:, 2], w[:, 1], w[:, 2], -w[:, 0], \
        -w[:, 1], w[:, 0]
    X[:, 0, 0] = X[:, 1, 1] = X[:, 2, 2] = sg
    X[:, :3, 3] = tau
    norm = float(np.abs(X).sum(axis=2).max()) if n else 0.0
    squarings = max(0, int(np.ceil(np.log2(norm / 0.25)))) if norm > 0.25 else 0
    X = X / (2.0 ** squarings)
    eye = np.broadcast_to(np.eye(4), X.shape)
    E = eye + X / 12.0
    for k in range(11, 0, -1):
        E = eye + (X @ E) / k
    for _ in range(squarings):
        E = E @ E
    return E


def retract(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Left retraction ``Exp(xi)·T`` of poses ``T [N, 8]`` by tangents ``xi [N, 7]`` (float64)."""
    E = _expm_algebra(xi)
    w = xi[:, 3:6]
    theta2 = (w * w).sum(axis=1)
    small = theta2 < 1e-6
    theta = np.sqrt(np.where(small, 1.0, theta2))
    imag = np.where(small, 0.5 - theta2 / 48 + theta2**2 / 3840, np.sin(theta / 2) / theta)
    real = np.where(small, 1 - theta2 / 8 + theta2**2 / 384, np.cos(theta / 2))
    ax, ay, az, aw = imag * w[:, 0], imag * w[:, 1], imag * w[:, 2], real
    bx, by, bz, bw = T[:, 3], T[:, 4], T[:, 5], T[:, 6]
    out = np.empty_like(T)
    out[:, :3] = (E[:, :3, :3] @ T[:, :3, None])[:, :, 0] + E[:, :3, 3]
    out[:, 3] = aw * bx + ax * bw + ay * bz - az * by
    out[:, 4] = aw * by - ax * bz + ay * bw + az * bx
    out[:, 5] = aw * bz + ax * by - ay * bx + az * bw
    out[:, 6] = aw * bw - ax * bx - ay * by - az * bz
    out[:, 7] = np.exp(xi[:, 6]) * T[:, 7]
    return out
