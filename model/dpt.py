"""The DPT regressor of the ``catmlp+dpt`` head: tokens from four depths -> a dense ``[B, C, H, W]`` map.

Layout and names follow the official state dict (``act_postprocess``, ``scratch.layer{1..4}_rn`` with the alias
list ``scratch.layer_rn``, ``scratch.refinenet{1..4}``, ``head``). Widths come from :class:`MASt3RConfig`.

Exact rewrites for speed: a fusion block's 1x1 ``out_conv`` is applied *before* its bilinear x2 upsampling
instead of after. Both are linear, one mixes channels and the other pixels, and bilinear weights sum to one, so
the result is the same up to rounding at a quarter of the cost. For CPU inference, the last fusion block's
upsampling and the head's first convolution run as one :func:`model.dpt_kernels.upsample_conv3x3`, and the
deepest layer's small stride-2 conv as a GEMM (:mod:`model.dpt_kernels`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.dpt_kernels import small_conv3x3, small_output, upsample_conv3x3, use_fast_path


def upsample2x(x: Tensor) -> Tensor:
    """Bilinear x2 upsampling with ``align_corners=True`` (the DPT convention)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))`` with 3x3 convs that keep the width."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(width, width, 3, padding=1)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv1(F.relu(x))
        out = self.conv2(F.relu(out))
        return out + x


class FusionBlock(nn.Module):
    """``out_conv(up2(RCU2(a + RCU1(b))))``; without ``b`` only RCU2 runs (``resConfUnit1`` then goes unused)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(width, width, 1)
        self.resConfUnit1 = ResidualConvUnit(width)
        self.resConfUnit2 = ResidualConvUnit(width)

    def forward(self, a: Tensor, b: Tensor | None = None, *, upsample: bool = True) -> Tensor:
        """The fused map, upsampled x2 unless ``upsample=False`` (the caller then upsamples)."""
        if b is not None:
            a = a + self.resConfUnit1(b)
        out = self.out_conv(self.resConfUnit2(a))
        return upsample2x(out) if upsample else out


class _Scratch(nn.Module):
    """Projection convs (no bias) to the fusion width, and the four fusion blocks."""

    def __init__(self, layer_dims: tuple[int, ...], width: int) -> None:
        super().__init__()
        self.layer1_rn = nn.Conv2d(layer_dims[0], width, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(layer_dims[1], width, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(layer_dims[2], width, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(layer_dims[3], width, 3, padding=1, bias=False)
        # The official module registers the same four convs a second time; kept so the state dicts match.
        self.layer_rn = nn.ModuleList([self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn])
        self.refinenet1 = FusionBlock(width)
        self.refinenet2 = FusionBlock(width)
        self.refinenet3 = FusionBlock(width)
        self.refinenet4 = FusionBlock(width)


class DPT(nn.Module):
    """DPT decoder from four token maps to ``num_channels`` per pixel at full image resolution.

    Args:
        token_dims: widths of the four hooked token lists (encoder width first, then the decoder width).
        layer_dims: reassemble widths (official 96, 192, 384, 768).
        feature_dim: fusion width (official 256).
        last_dim: last hidden width of the output head (official 128).
        num_channels: output channels (4: xyz + confidence logit).
    """

    def __init__(self, *, token_dims: tuple[int, ...], layer_dims: tuple[int, ...], feature_dim: int,
                 last_dim: int, num_channels: int) -> None:
        super().__init__()
        self.channels_last = True
        """Run the convolutions in channels-last memory format (faster on CPU and GPU; same values)."""
        self.scratch = _Scratch(layer_dims, feature_dim)
        self.head = nn.Sequential(
            nn.Conv2d(feature_dim, feature_dim // 2, 3, padding=1),
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            nn.Conv2d(feature_dim // 2, last_dim, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(last_dim, num_channels, 1),
        )
        d0, d1, d2, d3 = layer_dims
        self.act_postprocess = nn.ModuleList([
            nn.Sequential(nn.Conv2d(token_dims[0], d0, 1), nn.ConvTranspose2d(d0, d0, 4, stride=4)),
            nn.Sequential(nn.Conv2d(token_dims[1], d1, 1), nn.ConvTranspose2d(d1, d1, 2, stride=2)),
            nn.Sequential(nn.Conv2d(token_dims[2], d2, 1)),
            nn.Sequential(nn.Conv2d(token_dims[3], d3, 1), nn.Conv2d(d3, d3, 3, stride=2, padding=1)),
        ])

    def forward(self, tokens: list[Tensor], *, grid: tuple[int, int]) -> Tensor:
        """Map four ``[B, N, C_k]`` token lists on a ``grid = (H/16, W/16)`` to ``[B, num_channels, H, W]``."""
        ht, wt = grid
        maps = [t.transpose(1, 2).reshape(t.shape[0], t.shape[2], ht, wt) for t in tokens]
        if self.channels_last and maps[0].dtype != torch.float64:  # oneDNN/cuDNN convs prefer NHWC
            maps = [channels_last(m) for m in maps]
        l1, l2, l3 = (post(m) for post, m in zip(self.act_postprocess[:3], maps[:3], strict=True))
        l4 = self._reassemble_deepest(maps[3])
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(l1), s.layer2_rn(l2), s.layer3_rn(l3), s.layer4_rn(l4)
        path = s.refinenet4(l4)[:, :, : l3.shape[2], : l3.shape[3]]
        path = s.refinenet3(path, l3)
        path = s.refinenet2(path, l2)
        path = s.refinenet1(path, l1, upsample=False)  # [B, F, H/4, W/4]; upsampled with the head's first conv
        conv1 = self.head[0]
        if use_fast_path(path, in_channels=conv1.in_channels):
            x = upsample_conv3x3(path, conv1.weight, conv1.bias)
        else:
            x = conv1(upsample2x(path))
        return self.head[1:](x)

    def _reassemble_deepest(self, m: Tensor) -> Tensor:
        """The deepest layer's reassemble: 1x1 conv, then the stride-2 3x3 conv (a GEMM when small)."""
        proj, down = self.act_postprocess[3]
        m = proj(m)
        if use_fast_path(m, in_channels=down.in_channels, min_channels=256) and small_output(m, stride=2):
            return small_conv3x3(m, down.weight, down.bias, stride=2)
        return down(m)


def channels_last(x: Tensor) -> Tensor:
    """``x`` in channels-last memory format (faster convolutions on CPU); values unchanged."""
    return x.contiguous(memory_format=torch.channels_last)
