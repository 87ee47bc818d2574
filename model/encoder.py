"""The Siamese ViT encoder: patch embedding, RoPE2D blocks, final norm, with optional visual prompts."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

import torch
from torch import Tensor, nn

from model.config import MASt3RConfig
from model.prompts import run_prompted_blocks
from model.rope import grid_positions, rope_tables


class PatchEmbed(nn.Module):
    """Non-overlapping ``patch x patch`` conv (with bias) from RGB to ``dim``; tokens in row-major grid order."""

    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, dim, patch_size, stride=patch_size)

    def forward(self, img: Tensor) -> Tensor:
        """``[B, 3, H, W]`` -> ``[B, (H/p)*(W/p), dim]``."""
        return self.proj(img).flatten(2).transpose(1, 2)


def encode_tokens(img: Tensor, *, patch_embed: PatchEmbed, blocks: Sequence[Callable[..., Tensor]], norm: nn.LayerNorm,
                  cfg: MASt3RConfig, prompt: Tensor | None) -> Tensor:
    """Encoder tokens ``[B, N, D]`` (after ``norm``) of images ``[B, 3, H, W]``.

    Without a prompt, patch positions are the row-major grid from ``(0, 0)``. With a prompt ``[L, P, D]``, the
    prompt tokens sit at ``(0, 0)`` and the patches at ``grid + 1`` (see :mod:`model.prompts`).
    """
    x = patch_embed(img)
    ht, wt = img.shape[-2] // cfg.patch_size, img.shape[-1] // cfg.patch_size
    pos = grid_positions(ht, wt, device=img.device)
    if prompt is None:
        rope = rope_tables(pos, head_dim=cfg.enc_head_dim, base=cfg.rope_base, dtype=x.dtype)
        for block in blocks:
            x = block(x, rope)
    else:
        pos = torch.cat((torch.zeros(prompt.shape[1], 2, dtype=pos.dtype, device=pos.device), pos + 1))
        rope = rope_tables(pos, head_dim=cfg.enc_head_dim, base=cfg.rope_base, dtype=x.dtype)
        x = run_prompted_blocks(x, prompt, [partial(block, rope=rope) for block in blocks], mode=cfg.prompt_mode)
    return norm(x)
