"""Pinhole projection of camera-frame points to pixels and log-depth, with its Jacobian (torch, batched).

Convention: OpenCV camera, pixel ``(u, v)`` = (column, row) with integer centres; ``u = fx·x/z + cx``.
"""

from __future__ import annotations

import torch

from geometry.camera import Intrinsics

__all__ = ["project", "project_log_depth_jacobian"]


def project(P: torch.Tensor, K: Intrinsics, *, depth_eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points ``P [..., 3]``: returns pixels ``[..., 2]`` and a validity mask ``[...]`` (z > eps).

    Points with ``z <= depth_eps`` get pixel ``(0, 0)`` (never NaN or inf) and ``valid = False``.
    """
    z = P[..., 2]
    valid = z > depth_eps
    zs = torch.where(valid, z, torch.ones_like(z))
    u = K.fx * P[..., 0] / zs + K.cx
    v = K.fy * P[..., 1] / zs + K.cy
    uv = torch.stack([u, v], dim=-1)
    return torch.where(valid[..., None], uv, torch.zeros_like(uv)), valid


def project_log_depth_jacobian(P: torch.Tensor, K: Intrinsics, *, depth_eps: float = 1e-6) -> torch.Tensor:
    """Jacobian ``[..., 3, 3]`` of ``h(P) = (fx x/z + cx, fy y/z + cy, log z)`` w.r.t. ``P``.

    ``[[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2], [0, 0, 1/z]]``; rows of points with ``z <= depth_eps`` are zero.
    """
    x, y, z = P.unbind(-1)
    valid = z > depth_eps
    iz = torch.where(valid, 1.0 / torch.where(valid, z, torch.ones_like(z)), torch.zeros_like(z))
    o = torch.zeros_like(z)
    rows = [K.fx * iz, o, -K.fx * x * iz * iz,
            o, K.fy * iz, -K.fy * y * iz * iz,
            o, o, iz]
    return torch.stack(rows, dim=-1).reshape(*P.shape[:-1], 3, 3)
