"""Data passed between the network's stages: per-frame encoder features and per-view outputs."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from model.errors import ModelInputError
from model.rope import grid_positions


@dataclass(frozen=True)
class View:
    """One view's prediction of a pair, at the input resolution ``H x W``.

    For view 1, ``pts3d`` are view 1's pixels in view 1's camera frame; for view 2 they are view 2's pixels in
    **view 1's** camera frame (the official ``pts3d_in_other_view``). OpenCV axes; metres for metric checkpoints.
    """

    pts3d: Tensor
    """``[B, H, W, 3]`` points."""
    conf: Tensor
    """``[B, H, W]`` point confidence (``1 + exp`` for the official checkpoint, so >= 1)."""
    desc: Tensor
    """``[B, H, W, desc_dim]`` unit-norm local descriptors."""
    desc_conf: Tensor
    """``[B, H, W]`` descriptor confidence (``exp``, so >= 0)."""


@dataclass(frozen=True)
class Features:
    """Encoder output of a batch of images, cached per frame and decoded against any partner.

    ``tokens`` are the encoder's patch tokens after ``enc_norm`` (prompt tokens already dropped); they are also
    what retrieval descriptors are built from. ``prompt`` identifies the prompt version that produced them
    (None without a prompt); :meth:`model.MASt3R.decode` refuses to pair features made by different prompts.
    """

    tokens: Tensor
    """``[B, N, enc_dim]`` patch tokens, row-major over the token grid."""
    grid: tuple[int, int]
    """Token grid ``(H / patch, W / patch)``."""
    patch_size: int
    """Patch side in pixels."""
    prompt: tuple | None = None
    """Prompt identity (see :func:`model.prompts.prompt_tag`)."""
    pixels: Tensor | None = None
    """``[B, C (+ D), H, W]`` full-resolution pixel-branch features (demo-only ``pixel_branch`` networks), else
    None: the stem's ``C = pixel_branch`` channels, then (with ``desc_patch``) the ``D = desc_dim`` patch
    descriptors (:mod:`model.pixel_branch`)."""

    @property
    def image_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the encoded images, in pixels."""
        return self.grid[0] * self.patch_size, self.grid[1] * self.patch_size

    @property
    def pos(self) -> Tensor:
        """``[B, N, 2]`` int64 patch positions ``(y, x)``, row-major from ``(0, 0)`` (unshifted)."""
        pos = grid_positions(*self.grid, device=self.tokens.device)
        return pos.unsqueeze(0).expand(self.tokens.shape[0], -1, -1)

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def select(self, index: int | slice | Tensor) -> Features:
        """The features of a subset of the batch (index along dim 0; an int keeps a batch of one)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        pixels = None if self.pixels is None else self.pixels[index]
        return Features(tokens=self.tokens[index], grid=self.grid, patch_size=self.patch_size, prompt=self.prompt,
                        pixels=pixels)

    @staticmethod
    def stack(items: list[Features]) -> Features:
        """Concatenate features of equal grid and prompt along the batch (to decode many pairs at once)."""
        if not items:
            raise ModelInputError("Features.stack needs at least one item")
        first = items[0]
        for f in items[1:]:
            if f.grid != first.grid or f.prompt != first.prompt or f.patch_size != first.patch_size \
                    or (f.pixels is None) != (first.pixels is None):
                raise ModelInputError("Features.stack needs equal token grids and prompts; got "
                                      f"{first.grid}/{first.prompt} and {f.grid}/{f.prompt}")
        pixels = None if first.pixels is None else torch.cat([f.pixels for f in items], dim=0)  # type: ignore[misc]
        return Features(tokens=torch.cat([f.tokens for f in items], dim=0), grid=first.grid,
                        patch_size=first.patch_size, prompt=first.prompt, pixels=pixels)
