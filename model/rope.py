"""2-D rotary position embedding (RoPE2D) as used by CroCo/DUSt3R/MASt3R.

For a head vector of width ``h``, the first ``h/2`` channels are rotated by the token's row ``y`` and the last
``h/2`` by its column ``x``. Inside each half of width ``D = h/2``, channel ``j`` pairs with ``j + D/2``
("rotate-half" layout) and turns by ``theta_j = pos * base**(-2j/D)``.

Numerics: the inverse frequencies and the angles ``pos * inv_freq`` are always computed in float32, then cast to
the working dtype before cos/sin, which reproduces the official float64 outputs to rounding. Tables are float64
for float64 tokens and float32 otherwise; half-precision tokens are rotated in float32.
"""

from __future__ import annotations

import torch
from torch import Tensor


def rope_tables(pos: Tensor, *, head_dim: int, base: float, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """cos/sin tables for integer positions.

    Args:
        pos: ``[..., N, 2]`` integer positions ``(y, x)``.
        head_dim: per-head width ``h`` (divisible by 4).
        base: frequency base (100 for ``RoPE100``).
        dtype: working dtype of the tokens.

    Returns:
        ``(cos, sin)``, each ``[..., N, h]``, laid out ``[y | y | x | x]`` blocks of ``h/4`` to match the
        rotate-half pairing within each axis half.
    """
    if head_dim % 4:
        raise ValueError(f"RoPE2D needs a head width divisible by 4, got {head_dim}")
    half = head_dim // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=pos.device).float() / half))
    table_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    angles = pos.to(torch.float32).unsqueeze(-1) * inv_freq  # [..., N, 2, h/4], float32 like the official code
    angles = angles.to(table_dtype)
    ay, ax = angles[..., 0, :], angles[..., 1, :]
    full = torch.cat((ay, ay, ax, ax), dim=-1)
    return full.cos(), full.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate ``x`` ``[B, heads, N, h]`` by tables ``[N, h]`` (or broadcastable ``[B, 1, N, h]``)."""
    dtype = x.dtype
    if dtype != cos.dtype:
        x = x.to(cos.dtype)
    quarter = x.shape[-1] // 4
    xs = x.unflatten(-1, (2, 2, quarter))  # [..., axis, pair half, j]
    rotated = torch.stack((-xs[..., 1, :], xs[..., 0, :]), dim=-2).flatten(-3)
    out = x * cos + rotated * sin
    return out.to(dtype)


def grid_positions(height: int, width: int, *, device: torch.device | str = "cpu") -> Tensor:
    """Row-major ``[height*width, 2]`` int64 positions ``(y, x)`` of a token grid, starting at ``(0, 0)``."""
    ys = torch.arange(height, device=device)
    xs = torch.arange(width, device=device)
    return torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(-1, 2)
