"""Exact rewrites of two DPT steps that are faster for CPU inference (same maths, other summation order).

- :func:`upsample_conv3x3`: ``conv3x3(up2(x))`` (bilinear x2 with ``align_corners=True``, then a 3x3 convolution
  with zero padding 1) computed as nine 1x1 channel mixings at the *input* resolution followed by separable
  interpolation and shift-sums of the taps. Both steps are linear, so the order may change: the channel mixing
  then costs a quarter of the direct convolution's multiply-adds. Used for the head's first convolution, which
  follows the last fusion block's upsampling.
- :func:`small_conv3x3`: a 3x3 convolution as one GEMM on unfolded patches, faster than oneDNN when the output
  has only a few dozen positions and many channels (the stride-2 reassemble conv of the deepest DPT layer).

:func:`use_fast_path` says when these run: float32 on the CPU without autograd (gradients through the
interpolations would be slower than the direct path's), outside ``torch.compile`` (Inductor fuses the direct
path better), and wide enough layers (measured on a 2-core Xeon:
256->128 channels at 40x56: 22-27 ms against 38-52 ms direct; below 64 input channels there is no gain).
Results equal the direct path to float32 rounding (tests/model/test_dpt_kernels.py).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def use_fast_path(x: Tensor, *, in_channels: int, min_channels: int = 64) -> bool:
    """True when the CPU-inference rewrites should run for ``x`` (float32, CPU, no grad, >= ``min_channels``)."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_grad_enabled()
            and in_channels >= min_channels and not torch.compiler.is_compiling())


def upsample_conv3x3(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``conv2d(up2(x), weight, bias, padding=1)`` with ``up2`` bilinear x2, ``align_corners=True``.

    Args:
        x: ``[B, C, h, w]`` input (any memory format).
        weight: ``[O, C, 3, 3]`` convolution weight.
        bias: ``[O]`` or None.
    Returns:
        ``[B, O, 2h, 2w]`` in channels-last memory format.
    """
    b, c, h, w = x.shape
    o = weight.shape[0]
    hh, ww = 2 * h, 2 * w
    rows = x.permute(0, 2, 3, 1).reshape(b * h * w, c)
    # For each vertical tap dy: mix channels into (dx, o) at the input resolution, then upsample rows only
    # (the width is kept, which align_corners=True maps onto itself exactly).
    up_rows = []
    for dy in range(3):
        taps = weight[:, :, dy, :].permute(1, 2, 0).reshape(c, 3 * o)  # c -> (dx, o)
        mixed = (rows @ taps).view(b, h, w, 3 * o).permute(0, 3, 1, 2)
        up_rows.append(F.interpolate(mixed, size=(hh, w), mode="bilinear", align_corners=True))
    # Output row Y reads upsampled row Y + dy - 1 (zero outside the image).
    acc = up_rows[1]
    acc[:, :, 1:] += up_rows[0][:, :, :-1]
    acc[:, :, :-1] += up_rows[2][:, :, 1:]
    full = F.interpolate(acc, size=(hh, ww), mode="bilinear", align_corners=True)  # [B, 3*O, 2h, 2w]
    out = full[:, o : 2 * o] if bias is None else full[:, o : 2 * o] + bias.view(1, o, 1, 1)
    # Output column X reads upsampled column X + dx - 1.
    out[..., 1:] += full[:, :o, :, :-1]
    out[..., :-1] += full[:, 2 * o :, :, 1:]
    return out.contiguous(memory_format=torch.channels_last)


def small_conv3x3(x: Tensor, weight: Tensor, bias: Tensor | None, *, stride: int) -> Tensor:
    """``conv2d(x, weight, bias, stride=stride, padding=1)`` for a 3x3 kernel, as a GEMM on unfolded patches.

    Args:
        x: ``[B, C, H, W]``; weight ``[O, C, 3, 3]``; bias ``[O]`` or None.
    Returns:
        ``[B, O, (H - 1) // stride + 1, (W - 1) // stride + 1]``.
    """
    b, _, hgt, wid = x.shape
    o = weight.shape[0]
    cols = F.unfold(x, 3, padding=1, stride=stride)  # [B, C*9, L]
    flat = weight.reshape(1, o, -1).expand(b, -1, -1)
    out = torch.bmm(flat, cols) if bias is None else torch.baddbmm(bias.view(1, o, 1), flat, cols)
    return out.view(b, o, (hgt - 1) // stride + 1, (wid - 1) // stride + 1)


def small_output(x: Tensor, *, stride: int, max_positions: int = 64) -> bool:
    """True when a stride-``stride`` 3x3 conv of ``x`` has at most ``max_positions`` output positions."""
    hgt, wid = x.shape[-2:]
    return ((hgt - 1) // stride + 1) * ((wid - 1) // stride + 1) <= max_positions
