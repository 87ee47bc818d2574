"""Demo-only full-resolution pixel branch (``MASt3RConfig.pixel_branch > 0``; off in every official config).

The descriptors of a patch-16 ``catmlp`` head are a linear function of one token's features spread over 256
pixels, a strong bottleneck for a small trunk trained from scratch. The branch adds local image evidence:

- :class:`PixelStem` (one per network, run once per frame in :meth:`model.MASt3R.encode` and cached in
  :attr:`model.Features.pixels`): three 3x3 convolutions with ReLUs on the input image ``[B, 3, H, W]`` (the
  last one dilated by 2; receptive field 9 x 9 px) -> ``[B, C, H, W]`` features, ``C = pixel_branch``.
- :class:`LocalFuse` (one per head): the pixel-shuffled local-feature MLP output ``[B, desc_dim + two_confs, H,
  W]`` concatenated with the stem features, then a two-layer 1x1 projection (hidden width ``C``, ReLU) back to
  ``desc_dim + two_confs`` channels (descriptor + its confidence logit).
- With ``desc_upsample="bilinear"`` the local-feature MLP emits ``C`` features per token, upsampled bilinearly
  to the pixels before the fuse: no weights depend on the position inside a patch, so the descriptors cannot
  encode it (with the pixel-shuffled MLP a small-motion pair is matched by "same position inside the patch", a
  shortcut that the first demo-pix run fell into: its descriptors repeated with a 16 px period, independent of
  the image).
- :class:`DPTFuse` (one per head, with ``pixel_branch_dpt``): a 1x1 convolution of the stem features added to the
  DPT's four raw output channels (xyz, confidence logit); zero-initialised, so it starts as the plain DPT.

With ``pixel_branch = 0`` none of these modules exists and the network (and its state dict) is exactly the
official layout.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PixelStem(nn.Module):
    """Image ``[B, 3, H, W]`` in ``[-1, 1]`` -> ``[B, width, H, W]`` features (ReLU, so ``>= 0``)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        mid = max(width // 2, 8)
        self.conv1 = nn.Conv2d(3, mid, 3, padding=1)
        self.conv2 = nn.Conv2d(mid, width, 3, padding=1)
        self.conv3 = nn.Conv2d(width, width, 3, padding=2, dilation=2)

    def forward(self, img: Tensor) -> Tensor:
        x = torch.relu(self.conv1(img))
        x = torch.relu(self.conv2(x))
        return torch.relu(self.conv3(x))


class LocalFuse(nn.Module):
    """``cat(local [B, n_local, H, W], pixels [B, width, H, W])`` -> 1x1, ReLU, 1x1 -> ``[B, n_out, H, W]``.

    ``n_local`` defaults to ``n_out`` (the pixel-shuffled descriptor channels); with ``desc_upsample="bilinear"``
    it is the per-token feature width upsampled to the pixels.
    """

    def __init__(self, n_out: int, width: int, *, n_local: int | None = None) -> None:
        super().__init__()
        self.hidden = nn.Conv2d((n_out if n_local is None else n_local) + width, width, 1)
        self.out = nn.Conv2d(width, n_out, 1)

    def forward(self, local: Tensor, pixels: Tensor) -> Tensor:
        return self.out(torch.relu(self.hidden(torch.cat((local, pixels), dim=1))))


class DPTFuse(nn.Module):
    """``raw [B, 4, H, W] + conv1x1(pixels)``; the 1x1 starts at zero (the plain DPT output)."""

    def __init__(self, width: int, n_out: int = 4) -> None:
        super().__init__()
        self.proj = nn.Conv2d(width, n_out, 1)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, raw: Tensor, pixels: Tensor) -> Tensor:
        return raw + self.proj(pixels)
