"""The two cross-attending decoders, run in lock-step."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from torch import Tensor, nn

from model.config import MASt3RConfig
from model.rope import grid_positions, rope_tables


def decode_tokens(enc1: Tensor, enc2: Tensor, *, grid1: tuple[int, int], grid2: tuple[int, int],
                  embed: nn.Linear, blocks1: Sequence[Callable[..., Tensor]],
                  blocks2: Sequence[Callable[..., Tensor]], norm: nn.LayerNorm,
                  cfg: MASt3RConfig) -> tuple[list[Tensor], list[Tensor]]:
    """The token lists the heads read, one per side.

    Args:
        enc1, enc2: encoder tokens ``[B, N1, D]`` and ``[B, N2, D]`` (after ``enc_norm``).
        grid1, grid2: token grids ``(rows, cols)`` of the two views.

    Returns:
        Two lists of ``dec_depth + 1`` tensors: index 0 the encoder tokens, index k the output of decoder block
        k (``[B, N, d]``); the last entry has ``norm`` (``dec_norm``) applied. Layer l of each side reads layer
        l-1 of both sides.
    """
    f1, f2 = embed(enc1), embed(enc2)
    hd, base = cfg.dec_head_dim, cfg.rope_base
    rope1 = rope_tables(grid_positions(*grid1, device=enc1.device), head_dim=hd, base=base, dtype=f1.dtype)
    rope2 = rope1 if grid2 == grid1 else rope_tables(grid_positions(*grid2, device=enc2.device), head_dim=hd,
                                                     base=base, dtype=f2.dtype)
    out1, out2 = [enc1], [enc2]
    for blk1, blk2 in zip(blocks1, blocks2, strict=True):
        f1, f2 = blk1(f1, f2, rope1, rope2), blk2(f2, f1, rope2, rope1)
        out1.append(f1)
        out2.append(f2)
    out1[-1] = norm(out1[-1])
    out2[-1] = norm(out2[-1])
    return out1, out2
