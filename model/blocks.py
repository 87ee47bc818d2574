"""Transformer building blocks: MLP, self-/cross-attention with RoPE2D, encoder and decoder blocks.

Tokens are ``[B, N, C]``. Rotary tables are ``(cos, sin)`` pairs from :func:`model.rope.rope_tables`, shaped
``[N, head_dim]``; they are computed once per forward and shared by all blocks. Attention runs through
``torch.nn.functional.scaled_dot_product_attention`` (softmax(q kᵀ / sqrt(head_dim)) v).
Module and parameter names equal the official state-dict names (``norm1``, ``attn.qkv``, ``cross_attn.projq``...).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from model.rope import apply_rope

Rope = tuple[Tensor, Tensor]


class Mlp(nn.Module):
    """Linear -> exact GELU -> Linear."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _heads(x: Tensor, num_heads: int) -> Tensor:
    """``[B, N, C]`` -> ``[B, heads, N, C/heads]``."""
    b, n, c = x.shape
    return x.view(b, n, num_heads, c // num_heads).transpose(1, 2)


def _merge(x: Tensor) -> Tensor:
    """``[B, heads, N, h]`` -> ``[B, N, heads*h]``."""
    b, heads, n, h = x.shape
    return x.transpose(1, 2).reshape(b, n, heads * h)


class SelfAttention(nn.Module):
    """Multi-head self-attention with one fused qkv projection (output order ``[q | k | v]``, then heads)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, rope: Rope) -> Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).view(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q = apply_rope(q, *rope)
        k = apply_rope(k, *rope)
        return self.proj(_merge(F.scaled_dot_product_attention(q, k, v)))


class CrossAttention(nn.Module):
    """Multi-head cross-attention: queries from one view, keys/values from the other (token counts may differ)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, memory: Tensor, rope_x: Rope, rope_m: Rope) -> Tensor:
        q = apply_rope(_heads(self.projq(x), self.num_heads), *rope_x)
        k = apply_rope(_heads(self.projk(memory), self.num_heads), *rope_m)
        v = _heads(self.projv(memory), self.num_heads)
        return self.proj(_merge(F.scaled_dot_product_attention(q, k, v)))


class EncoderBlock(nn.Module):
    """Pre-norm ViT block: ``x += Attn(LN1(x)); x += MLP(LN2(x))``."""

    def __init__(self, dim: int, num_heads: int, *, mlp_ratio: float, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: Tensor, rope: Rope) -> Tensor:
        x = x + self.attn(self.norm1(x), rope)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """CroCo decoder block for side x with the other side's previous-layer tokens y as memory.

    ``x += SelfAttn(LN1(x)); y' = LN_y(y); x += CrossAttn(LN2(x), y'); x += MLP(LN3(x))``.
    """

    def __init__(self, dim: int, num_heads: int, *, mlp_ratio: float, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, num_heads)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.norm3 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim)
        self.norm_y = nn.LayerNorm(dim, eps=eps)

    def forward(self, x: Tensor, y: Tensor, rope_x: Rope, rope_y: Rope) -> Tensor:
        x = x + self.attn(self.norm1(x), rope_x)
        x = x + self.cross_attn(self.norm2(x), self.norm_y(y), rope_x, rope_y)
        return x + self.mlp(self.norm3(x))
