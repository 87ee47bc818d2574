"""RoPE2D: layout, relativity, and the float32-angle rule."""

from __future__ import annotations

import math

import torch

from model.rope import apply_rope, grid_positions, rope_tables


def test_grid_positions_row_major():
    pos = grid_positions(2, 3)
    assert pos.tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]


def test_layout_matches_formula():
    h, base = 16, 100.0
    pos = torch.tensor([[3, 5]])
    x = torch.randn(1, 1, 1, h, dtype=torch.float64)
    out = apply_rope(x, *rope_tables(pos, head_dim=h, base=base, dtype=torch.float64))[0, 0, 0]
    d = h // 2
    want = torch.empty(h, dtype=torch.float64)
    for axis, p in ((0, 3), (1, 5)):  # y half first, then x half
        part = x[0, 0, 0, axis * d : (axis + 1) * d]
        for j in range(d // 2):
            theta = p * base ** (-2 * j / d)
            u, v = part[j], part[j + d // 2]
            want[axis * d + j] = u * math.cos(theta) - v * math.sin(theta)
            want[axis * d + j + d // 2] = v * math.cos(theta) + u * math.sin(theta)
    torch.testing.assert_close(out, want, rtol=1e-6, atol=1e-6)  # float32 angles: ~1e-7 off the exact ones


def test_relative_scores():
    """q·k after RoPE depends only on the position difference."""
    h = 12
    q, k = torch.randn(1, 1, 1, h, dtype=torch.float64), torch.randn(1, 1, 1, h, dtype=torch.float64)

    def score(pq, pk):
        tq = rope_tables(torch.tensor([pq]), head_dim=h, base=100.0, dtype=torch.float64)
        tk = rope_tables(torch.tensor([pk]), head_dim=h, base=100.0, dtype=torch.float64)
        return float((apply_rope(q, *tq) * apply_rope(k, *tk)).sum())

    assert abs(score((1, 2), (4, 0)) - score((11, 7), (14, 5))) < 1e-6


def test_angles_are_float32_even_in_float64():
    pos = torch.tensor([[123, 77]])
    cos, _ = rope_tables(pos, head_dim=8, base=100.0, dtype=torch.float64)
    inv = 1.0 / (100.0 ** (torch.arange(0, 4, 2).float() / 4))
    angle32 = (torch.tensor(77.0) * inv[1]).double()
    assert cos.dtype == torch.float64
    assert cos[0, 7].item() == math.cos(angle32.item())


def test_half_precision_rotated_in_float32():
    x = torch.randn(1, 2, 4, 8).to(torch.bfloat16)
    out = apply_rope(x, *rope_tables(grid_positions(2, 2), head_dim=8, base=100.0, dtype=torch.bfloat16))
    assert out.dtype == torch.bfloat16
