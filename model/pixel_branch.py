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

- :class:`PatchDescriptor` (one per network, with ``desc_patch = k``; run in :meth:`model.MASt3R.encode` beside the
  stem and cached after the stem's channels in :attr:`model.Features.pixels`): a linear ``k x k`` convolution
  ``3 -> desc_dim`` of the image, added to the token path's descriptor (times ``desc_token_scale``) before the L2
  norm. Initialised from the principal components of mean-subtracted training patches
  (:func:`pca_patch_filters`), it gives descriptors that follow the image at the pixel level from the first step,
  which the token path (8 x 6 tokens at 128 x 96, upsampled 16 x) cannot; both views share it, so the same surface
  patch gets the same descriptor in both images.
- :class:`DescConfHead` (one per head, with ``desc_conf_head="detached"``): the descriptor confidence logit from
  detached copies of the local features, the stem features and the patch descriptors (and its norm, a measure of
  local contrast), so that training the confidence can never move the descriptors.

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


class PatchDescriptor(nn.Module):
    """Image ``[B, 3, H, W]`` -> ``[B, desc_dim, H, W]``: one linear ``kernel x kernel`` convolution, no bias."""

    def __init__(self, desc_dim: int, kernel: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, desc_dim, kernel, padding=kernel // 2, bias=False)

    def forward(self, img: Tensor) -> Tensor:
        return self.conv(img)


def pca_patch_filters(images: Tensor, *, kernel: int, n_filters: int, max_patches: int = 200_000,
                      generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """The first ``n_filters`` principal components of the ``kernel x kernel`` RGB patches of ``images``.

    Args:
        images: ``[N, 3, H, W]`` float images in ``[-1, 1]`` (network input).
        kernel: odd patch side.
        n_filters: number of components (the descriptor width).
        max_patches: patches drawn at random (without replacement) from all positions of all images.

    Each patch has its own per-channel mean subtracted first, so the components are blind to the local colour
    offset (they respond to texture, not to brightness). Returns ``weight [n_filters, 3, kernel, kernel]`` (unit
    rows, strongest component first; usable as :class:`PatchDescriptor`'s ``conv.weight``) and the ``[n_filters]``
    eigenvalues (patch variance along each component).
    """
    if kernel % 2 == 0 or kernel < 1:
        raise ValueError(f"kernel must be odd and positive, got {kernel}")
    n_dim = 3 * kernel * kernel
    if n_filters > n_dim:
        raise ValueError(f"n_filters {n_filters} exceeds the patch dimension {n_dim}")
    cols = torch.nn.functional.unfold(images.double(), kernel)  # [N, 3*k*k, L]
    patches = cols.transpose(1, 2).reshape(-1, 3, kernel * kernel)
    if patches.shape[0] > max_patches:
        pick = torch.randperm(patches.shape[0], generator=generator)[:max_patches]
        patches = patches[pick]
    patches = (patches - patches.mean(-1, keepdim=True)).reshape(-1, n_dim)
    cov = patches.T @ patches / max(1, patches.shape[0])
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    order = torch.argsort(evals, descending=True)[:n_filters]
    weight = evecs[:, order].T.reshape(n_filters, 3, kernel, kernel)
    return weight.float(), evals[order].float()


class DescConfHead(nn.Module):
    """Descriptor-confidence logit ``[B, 1, H, W]`` from detached features (its gradient stops at its inputs).

    Input: ``cat(local [B, n_local, H, W], stem [B, C, H, W], patch [B, D, H, W], |patch| [B, 1, H, W])``, all
    detached; then 1x1, ReLU, 1x1.
    """

    def __init__(self, n_in: int, width: int) -> None:
        super().__init__()
        self.hidden = nn.Conv2d(n_in, width, 1)
        self.out = nn.Conv2d(width, 1, 1)

    def forward(self, *features: Tensor) -> Tensor:
        x = torch.cat([f.detach() for f in features], dim=1)
        return self.out(torch.relu(self.hidden(x)))
