"""Sim(3) on plain tensors: poses ``[..., 8]`` = ``[tx, ty, tz, qx, qy, qz, qw, s]``.

Layout and conventions (DEVELOPERS.md, mast3r_slam.md §0): Hamilton unit quaternion, scalar last; acting on a point
``T·p = s·R(q)·p + t``; ``T_a_b`` maps frame ``b`` into frame ``a`` and ``compose(T_a_b, T_b_c) = T_a_c``.
Tangent vectors are ``[..., 7]`` = ``[tau(3), omega(3), sigma(1)]``; the retraction is left-multiplicative,
``retract(T, xi) = Exp(xi)·T``.

Every function is pure, broadcasts over leading dimensions, keeps the input dtype and device, and is differentiable.
``exp``/``log`` evaluate their closed forms in float64 internally (the small-angle branches of the float32 closed form
lose most of their digits), then cast back.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "act",
    "act_jacobian",
    "ad",
    "adjoint",
    "compose",
    "exp",
    "from_matrix",
    "identity",
    "inverse",
    "log",
    "normalize",
    "quat_mul",
    "quat_to_rotmat",
    "relative",
    "retract",
    "right_jacobian_inv",
    "rotmat_to_quat",
    "skew",
    "to_matrix",
]

_THETA_EPS = 1e-5
"""Below this rotation angle (rad) ``exp`` uses the theta -> 0 limits of its coefficients."""
_SIGMA_EPS = 1e-9
"""Below this |log-scale| ``exp`` uses the sigma -> 0 limits of its coefficients."""


def _check(x: torch.Tensor, n: int, name: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.shape[-1:] != (n,):
        raise ValueError(f"{name} must have shape [..., {n}], got {tuple(x.shape)}")


def identity(*shape: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
    """Identity poses of shape ``[*shape, 8]`` (zero translation, unit quaternion, unit scale)."""
    out = torch.zeros(*shape, 8, dtype=dtype, device=device)
    out[..., 6] = 1.0
    out[..., 7] = 1.0
    return out


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices ``[..., 3, 3]`` of vectors ``[..., 3]``: ``skew(a) @ b = a x b``."""
    _check(v, 3, "v")
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a ⊗ b`` of quaternions ``[..., 4]`` stored ``[x, y, z, w]``."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], dim=-1)


def _quat_rotate(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Rotate points ``p [..., 3]`` by unit quaternions ``q [..., 4]`` (xyzw)."""
    qv, qw = q[..., :3], q[..., 3:]
    uv = 2.0 * torch.cross(qv, p, dim=-1)
    return p + qw * uv + torch.cross(qv, uv, dim=-1)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]`` (xyzw)."""
    _check(q, 4, "q")
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` (xyzw, ``w >= 0``) of rotation matrices ``[..., 3, 3]``.

    Shepperd's method: of the four algebraically equivalent formulas the one with the largest pivot is used, so the
    result is accurate for every rotation (including 180 degrees).
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape [..., 3, 3], got {tuple(R.shape)}")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    pivots = torch.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    # Candidates (unnormalised, each = 4 * pivot-component * q).
    cw = torch.stack([m21 - m12, m02 - m20, m10 - m01, 1 + tr], dim=-1)
    cx = torch.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], dim=-1)
    cy = torch.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], dim=-1)
    cz = torch.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], dim=-1)
    cands = torch.stack([cw, cx, cy, cz], dim=-2)  # [..., 4, 4]
    best = pivots.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def normalize(T: torch.Tensor) -> torch.Tensor:
    """Poses with their quaternion re-normalised to unit length (call after long chains of compositions)."""
    _check(T, 8, "T")
    q = T[..., 3:7]
    return torch.cat([T[..., :3], q / q.norm(dim=-1, keepdim=True), T[..., 7:]], dim=-1)


def compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Product ``a·b`` (apply ``b`` first): ``compose(T_a_b, T_b_c) = T_a_c``. Broadcasts ``[..., 8]``."""
    _check(a, 8, "a")
    _check(b, 8, "b")
    ta, qa, sa = a[..., :3], a[..., 3:7], a[..., 7:]
    tb, qb, sb = b[..., :3], b[..., 3:7], b[..., 7:]
    qa, qb = torch.broadcast_tensors(qa, qb)
    t = sa * _quat_rotate(qa, tb) + ta
    return torch.cat([t, quat_mul(qa, qb), sa * sb], dim=-1)


def inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse pose ``T^-1 = (R^T, -s^-1 R^T t, s^-1)``."""
    _check(T, 8, "T")
    t, q, s = T[..., :3], T[..., 3:7], T[..., 7:]
    qi = torch.cat([-q[..., :3], q[..., 3:]], dim=-1)
    return torch.cat([-_quat_rotate(qi, t) / s, qi, 1.0 / s], dim=-1)


def relative(T_w_i: torch.Tensor, T_w_j: torch.Tensor) -> torch.Tensor:
    """Relative pose ``T_i_j = T_w_i^-1 · T_w_j`` (maps frame ``j`` into frame ``i``)."""
    return compose(inverse(T_w_i), T_w_j)


def act(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Transform points: ``s·R·p + t``. ``T [..., 8]`` broadcasts against ``p [..., 3]``.

    For many points under one pose pass ``T`` as ``[8]`` or ``[1, 8]`` and ``p`` as ``[N, 3]``; a matrix product is
    used in that case, which is much faster than the quaternion formula.
    """
    _check(T, 8, "T")
    _check(p, 3, "p")
    if T.numel() == 8 and T.dim() <= p.dim():
        Tf = T.reshape(8)
        R = quat_to_rotmat(Tf[3:7]) * Tf[7]
        return p @ R.transpose(0, 1) + Tf[:3]
    return T[..., 7:] * _quat_rotate_bcast(T[..., 3:7], p) + T[..., :3]


def _quat_rotate_bcast(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``_quat_rotate`` with broadcasting between ``q [..., 4]`` and ``p [..., 3]``."""
    shape = torch.broadcast_shapes(q.shape[:-1], p.shape[:-1])
    return _quat_rotate(q.expand(*shape, 4), p.expand(*shape, 3))


def to_matrix(T: torch.Tensor) -> torch.Tensor:
    """Homogeneous ``[..., 4, 4]`` matrices ``[[sR, t], [0, 1]]``."""
    _check(T, 8, "T")
    sR = quat_to_rotmat(T[..., 3:7]) * T[..., 7:, None]
    top = torch.cat([sR, T[..., :3, None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def from_matrix(M: torch.Tensor) -> torch.Tensor:
    """Poses ``[..., 8]`` from ``[..., 4, 4]`` (or ``[..., 3, 4]``) matrices whose top-left block is ``s·R``.

    Raises ``ValueError`` if the block has a non-positive determinant (a reflection or a degenerate matrix).
    """
    if M.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"M must have shape [..., 4, 4] or [..., 3, 4], got {tuple(M.shape)}")
    A = M[..., :3, :3]
    det = torch.linalg.det(A)
    if bool((det <= 0).any()):
        raise ValueError("from_matrix: the 3x3 block must be s*R with s > 0 and R a rotation (determinant > 0)")
    s = det.abs().pow(1.0 / 3.0)
    R = A / s[..., None, None]
    return torch.cat([M[..., :3, 3], rotmat_to_quat(R), s[..., None]], dim=-1)


def _w_coeffs(theta: torch.Tensor, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Coefficients ``(C, A, B)`` of ``W = C·I + A·[w]x + B·[w]x^2`` (float64 inputs), all branches of §0."""
    small_t = theta < _THETA_EPS
    small_s = sigma.abs() < _SIGMA_EPS
    one = torch.ones_like(theta)
    th = torch.where(small_t, one, theta)  # safe denominators
    sg = torch.where(small_s, one, sigma)
    s = torch.exp(sigma)
    # C = (e^sigma - 1) / sigma, exact via expm1.
    C = torch.where(small_s, one, torch.expm1(sg) / sg)
    # sigma = 0, theta > 0.
    A_s0 = 2.0 * torch.sin(th / 2) ** 2 / th**2
    B_s0 = (th - torch.sin(th)) / th**3
    # theta = 0, sigma != 0: A0 = int_0^1 u e^{su} du, B0 = int_0^1 u^2/2 e^{su} du (series when |sigma| < 0.1).
    big = sg.abs() > 0.1
    sb = torch.where(big, sg, one)
    A_t0_closed = ((sb - 1) * torch.exp(sb) + 1) / sb**2
    B_t0_closed = (torch.exp(sb) * (sb**2 / 2 - sb + 1) - 1) / sb**3
    A_t0_ser = torch.zeros_like(sg)
    B_t0_ser = torch.zeros_like(sg)
    term = torch.ones_like(sg)
    for k in range(12):
        if k > 0:
            term = term * sg / k
        A_t0_ser = A_t0_ser + term / (k + 2)
        B_t0_ser = B_t0_ser + term / (2 * (k + 3))
    A_t0 = torch.where(big, A_t0_closed, A_t0_ser)
    B_t0 = torch.where(big, B_t0_closed, B_t0_ser)
    # General case.
    a = s * torch.sin(th)
    b = s * torch.cos(th)
    c = th**2 + sg**2
    A_g = (a * sg + (1 - b) * th) / (th * c)
    B_g = (C - ((b - 1) * sg + a * th) / c) / th**2
    half, sixth = 0.5 * one, one / 6.0
    A = torch.where(small_s, torch.where(small_t, half, A_s0), torch.where(small_t, A_t0, A_g))
    B = torch.where(small_s, torch.where(small_t, sixth, B_s0), torch.where(small_t, B_t0, B_g))
    return C, A, B


def _w_matrix(omega: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    theta = omega.norm(dim=-1)
    C, A, B = _w_coeffs(theta, sigma)
    K = skew(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(K)
    return C[..., None, None] * eye + A[..., None, None] * K + B[..., None, None] * (K @ K)


def exp(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map: tangent ``[..., 7]`` = ``[tau, omega, sigma]`` to pose ``[..., 8]``.

    Rotation ``q = (sin(θ/2)/θ·ω, cos(θ/2))``, scale ``e^σ``, translation ``W·τ`` with ``W`` as in mast3r_slam.md §0.
    """
    _check(xi, 7, "xi")
    dtype = xi.dtype
    x = xi.to(torch.float64)
    tau, omega, sigma = x[..., :3], x[..., 3:6], x[..., 6]
    theta2 = (omega * omega).sum(-1)
    theta = theta2.sqrt()
    small = theta2 < 1e-6
    th = torch.where(small, torch.ones_like(theta), theta)
    imag = torch.where(small, 0.5 - theta2 / 48 + theta2**2 / 3840, torch.sin(th / 2) / th)
    real = torch.where(small, 1 - theta2 / 8 + theta2**2 / 384, torch.cos(th / 2))
    q = torch.cat([imag[..., None] * omega, real[..., None]], dim=-1)
    t = (_w_matrix(omega, sigma) @ tau[..., None])[..., 0]
    return torch.cat([t, q, torch.exp(sigma)[..., None]], dim=-1).to(dtype)


def log(T: torch.Tensor) -> torch.Tensor:
    """Logarithm map: pose ``[..., 8]`` to tangent ``[..., 7]`` with rotation angle in ``[0, π]``."""
    _check(T, 8, "T")
    dtype = T.dtype
    x = T.to(torch.float64)
    t, q, s = x[..., :3], x[..., 3:7], x[..., 7]
    if bool((s <= 0).any()):
        raise ValueError("log: Sim(3) scale must be positive")
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., 3:] < 0, -q, q)
    v, w = q[..., :3], q[..., 3]
    n = v.norm(dim=-1)
    small = n < 1e-6
    n_safe = torch.where(small, torch.ones_like(n), n)
    w_safe = torch.where(small, torch.ones_like(w), w)
    factor = torch.where(small, 2.0 / w_safe * (1 - n**2 / (3 * w_safe**2)), 2.0 * torch.atan2(n, w) / n_safe)
    omega = factor[..., None] * v
    sigma = torch.log(s)
    W = _w_matrix(omega, sigma)
    tau = torch.linalg.solve(W, t[..., None])[..., 0]
    return torch.cat([tau, omega, sigma[..., None]], dim=-1).to(dtype)


def retract(T: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Left retraction ``Exp(xi)·T`` (the update every Gauss-Newton solver in this project applies).

    A single float64 CPU pose ``T [8]`` with ``xi [7]`` (the tracker's case, once per Gauss-Newton iteration) is
    computed on Python floats by :func:`_retract_one`: the same formulas without ~100 tiny tensor ops (agrees with
    the tensor path to float64 round-off).
    """
    if (T.shape == (8,) and xi.shape == (7,) and T.dtype == torch.float64 and T.device.type == "cpu"
            and xi.device.type == "cpu" and not (T.requires_grad or xi.requires_grad)):
        return _retract_one(T, xi)
    return compose(exp(xi), T)


def _w_coeffs_one(theta: float, sigma: float) -> tuple[float, float, float]:
    """:func:`_w_coeffs` for one ``(theta, sigma)`` on Python floats (the same branches and formulas)."""
    small_t = theta < _THETA_EPS
    small_s = abs(sigma) < _SIGMA_EPS
    if small_s:
        if small_t:
            return 1.0, 0.5, 1.0 / 6.0
        return 1.0, 2.0 * math.sin(theta / 2) ** 2 / theta**2, (theta - math.sin(theta)) / theta**3
    C = math.expm1(sigma) / sigma
    if small_t:
        if abs(sigma) > 0.1:
            e = math.exp(sigma)
            return C, ((sigma - 1) * e + 1) / sigma**2, (e * (sigma**2 / 2 - sigma + 1) - 1) / sigma**3
        A = B = 0.0
        term = 1.0
        for k in range(12):
            if k > 0:
                term = term * sigma / k
            A = A + term / (k + 2)
            B = B + term / (2 * (k + 3))
        return C, A, B
    s = math.exp(sigma)
    a, b = s * math.sin(theta), s * math.cos(theta)
    c = theta**2 + sigma**2
    return C, (a * sigma + (1 - b) * theta) / (theta * c), (C - ((b - 1) * sigma + a * theta) / c) / theta**2


def _retract_one(T: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """``Exp(xi)·T`` for one float64 pose ``[8]`` and tangent ``[7]``, on Python floats."""
    tx, ty, tz, ux, uy, uz, sg = xi.tolist()
    theta2 = ux * ux + uy * uy + uz * uz
    theta = math.sqrt(theta2)
    if theta2 < 1e-6:
        imag, real = 0.5 - theta2 / 48 + theta2**2 / 3840, 1 - theta2 / 8 + theta2**2 / 384
    else:
        imag, real = math.sin(theta / 2) / theta, math.cos(theta / 2)
    ax, ay, az, aw = imag * ux, imag * uy, imag * uz, real
    C, A, B = _w_coeffs_one(theta, sg)
    # W·tau with W = C·I + A·[w]x + B·[w]x^2:  [w]x tau = w x tau,  [w]x^2 tau = w x (w x tau)
    cx, cy, cz = uy * tz - uz * ty, uz * tx - ux * tz, ux * ty - uy * tx
    ccx, ccy, ccz = uy * cz - uz * cy, uz * cx - ux * cz, ux * cy - uy * cx
    dx, dy, dz = C * tx + A * cx + B * ccx, C * ty + A * cy + B * ccy, C * tz + A * cz + B * ccz
    ds = math.exp(sg)
    bx, by, bz, bqx, bqy, bqz, bqw, bs = T.tolist()
    # rotate b's translation by the increment's quaternion: p + w·uv + qv x uv with uv = 2 qv x p
    uvx, uvy, uvz = 2 * (ay * bz - az * by), 2 * (az * bx - ax * bz), 2 * (ax * by - ay * bx)
    rx = bx + aw * uvx + (ay * uvz - az * uvy)
    ry = by + aw * uvy + (az * uvx - ax * uvz)
    rz = bz + aw * uvz + (ax * uvy - ay * uvx)
    return torch.tensor([
        ds * rx + dx, ds * ry + dy, ds * rz + dz,
        aw * bqx + ax * bqw + ay * bqz - az * bqy,
        aw * bqy - ax * bqz + ay * bqw + az * bqx,
        aw * bqz + ax * bqy - ay * bqx + az * bqw,
        aw * bqw - ax * bqx - ay * bqy - az * bqz,
        ds * bs,
    ], dtype=torch.float64)


def adjoint(T: torch.Tensor) -> torch.Tensor:
    """Adjoint matrices ``[..., 7, 7]`` with ``T·Exp(xi)·T^-1 = Exp(Adj(T)·xi)``.

    ``Adj = [[sR, [t]x R, -t], [0, R, 0], [0, 0, 1]]``. Row-vector Jacobians transfer as ``J @ Adj(T)``: if
    ``P = T_i^-1·T_j·X`` with left perturbations, ``dP/dxi_j = J_local @ adjoint(inverse(T_i))``.
    """
    _check(T, 8, "T")
    t, s = T[..., :3], T[..., 7:]
    R = quat_to_rotmat(T[..., 3:7])
    out = T.new_zeros(*T.shape[:-1], 7, 7)
    out[..., :3, :3] = s[..., None] * R
    out[..., :3, 3:6] = skew(t) @ R
    out[..., :3, 6] = -t
    out[..., 3:6, 3:6] = R
    out[..., 6, 6] = 1.0
    return out


def ad(xi: torch.Tensor) -> torch.Tensor:
    """Adjoint matrices ``[..., 7, 7]`` of tangents ``xi [..., 7]`` (the Lie bracket: ``ad(a) @ b = [a, b]``).

    ``ad = [[[omega]x + sigma·I, [tau]x, -tau], [0, [omega]x, 0], [0, 0, 0]]``, the derivative of
    :func:`adjoint` at the identity, so that ``adjoint(exp(xi)) = matrix_exp(ad(xi))``. To first order
    ``log(exp(a)·exp(b)) = a + b + ad(a) @ b / 2``.
    """
    _check(xi, 7, "xi")
    tau, omega, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6]
    W = skew(omega)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(W)
    out = xi.new_zeros(*xi.shape[:-1], 7, 7)
    out[..., :3, :3] = W + sigma[..., None, None] * eye
    out[..., :3, 3:6] = skew(tau)
    out[..., :3, 6] = -tau
    out[..., 3:6, 3:6] = W
    return out


def right_jacobian_inv(xi: torch.Tensor) -> torch.Tensor:
    """``[..., 7, 7]`` inverse right Jacobians of the logarithm: ``log(exp(xi)·exp(b)) = xi + J @ b + O(|b|²)``.

    The Bernoulli series ``I + ad/2 + ad²/12 - ad⁴/720 + ad⁶/30240`` of ``ad(xi)`` (:func:`ad`), truncated after the
    sixth power: exact to ~1e-8 for rotations and log-scales up to 0.5, the size of a pose graph's residuals (use it
    for small ``xi``; the series diverges at a rotation of 2π).
    """
    A = ad(xi)
    A2 = A @ A
    A4 = A2 @ A2
    eye = torch.eye(7, dtype=xi.dtype, device=xi.device).expand_as(A)
    return eye + A / 2 + A2 / 12 - A4 / 720 + (A4 @ A2) / 30240


def act_jacobian(P: torch.Tensor) -> torch.Tensor:
    """Jacobian ``[..., 3, 7]`` of ``Exp(δ)·P`` w.r.t. ``δ`` at ``δ = 0``: ``[I | -[P]x | P]``.

    ``P [..., 3]`` is the already transformed point (left perturbation, mast3r_slam.md §0).
    """
    _check(P, 3, "P")
    eye = torch.eye(3, dtype=P.dtype, device=P.device).expand(*P.shape[:-1], 3, 3)
    return torch.cat([eye, -skew(P), P[..., None]], dim=-1)

