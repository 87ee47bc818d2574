"""A tiny prompt-conditioned two-view network with the model package's interface, for fast tuner unit tests.

It is not MASt3R: a few attention layers over 8x8 patches with VPT-deep prompt tokens, cross-attention between the
two views and a per-patch linear head. It exercises the tuner's logic (gradients to the prompt only, frozen
weights, safety checks) in milliseconds; the tests in test_tuner_model.py repeat the key checks on the real small
model preset.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class ToyView:
    pts3d: Tensor
    conf: Tensor


@dataclass
class ToyFeatures:
    tokens: Tensor
    hw: tuple[int, int]


class ToyNet(nn.Module):
    def __init__(self, *, dim: int = 16, depth: int = 2, patch: int = 8, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.dim, self.depth, self.patch = dim, depth, patch
        self.embed = nn.Conv2d(3, dim, patch, patch)
        self.qkv = nn.ModuleList(nn.Linear(dim, 3 * dim) for _ in range(depth))
        self.mlp = nn.ModuleList(nn.Linear(dim, dim) for _ in range(depth))
        self.cross = nn.Linear(dim, 3 * dim)
        self.head = nn.Linear(dim, 4 * patch * patch)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) / max(1, p.shape[-1]) ** 0.5)

    def new_prompt(self, n_tokens: int | None = None) -> Tensor:
        p = next(self.parameters())
        return torch.zeros(self.depth, 32 if n_tokens is None else n_tokens, self.dim, dtype=p.dtype, device=p.device)

    def encode(self, img: Tensor, *, prompt: Tensor | None = None) -> ToyFeatures:
        b, _, h, w = img.shape
        x = self.embed(img).flatten(2).transpose(1, 2)
        for i in range(self.depth):
            n = 0
            if prompt is not None:
                n = prompt.shape[1]
                x = torch.cat([prompt[i].unsqueeze(0).expand(b, -1, -1), x], dim=1)
            q, k, v = self.qkv[i](x).chunk(3, dim=-1)
            x = x + F.scaled_dot_product_attention(q, k, v)
            x = x + torch.tanh(self.mlp[i](x))
            x = x[:, n:]
        return ToyFeatures(tokens=x, hw=(h, w))

    def _side(self, x: Tensor, y: Tensor, hw: tuple[int, int]) -> ToyView:
        q, _, _ = self.cross(x).chunk(3, dim=-1)
        _, k, v = self.cross(y).chunk(3, dim=-1)
        x = x + F.scaled_dot_product_attention(q, k, v)
        out = self.head(x)
        h, w = hw
        p = self.patch
        out = out.transpose(1, 2).reshape(x.shape[0], 4 * p * p, h // p, w // p)
        out = F.pixel_shuffle(out, p).permute(0, 2, 3, 1)
        return ToyView(pts3d=out[..., :3] + torch.tensor([0.0, 0.0, 2.0], dtype=out.dtype),
                       conf=1 + out[..., 3].exp())

    def decode(self, f1: ToyFeatures, f2: ToyFeatures) -> tuple[ToyView, ToyView]:
        return self._side(f1.tokens, f2.tokens, f1.hw), self._side(f2.tokens, f1.tokens, f2.hw)

    def pair(self, img1: Tensor, img2: Tensor, *, prompt: Tensor | None = None) -> tuple[ToyView, ToyView]:
        return self.decode(self.encode(img1, prompt=prompt), self.encode(img2, prompt=prompt))
