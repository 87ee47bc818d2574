"""Small exact tensor kernels that make the frontend's hot loops fast in eager PyTorch on the CPU.

``torch.where`` with a data-dependent boolean mask runs a branchy scalar loop on the CPU (about ten times the cost
of a multiply on the same number of elements, measured with ``bench/frontend.py``'s inputs); :func:`select` gives
the identical result with three vectorised integer ops on the values' bit patterns. On other devices it is
``torch.where``.
"""

from __future__ import annotations

import torch

__all__ = ["select"]

_BITS = {torch.float32: torch.int32, torch.float64: torch.int64, torch.float16: torch.int16,
         torch.bfloat16: torch.int16, torch.int32: torch.int32, torch.int64: torch.int64, torch.int16: torch.int16}


def select(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor | float) -> torch.Tensor:
    """``torch.where(mask, a, b)``, bit for bit (NaN, inf and signed zeros included), for same-dtype ``a`` and ``b``.

    ``mask`` bool, broadcastable to ``a``; ``b`` a tensor of ``a``'s shape and dtype or a Python number. The result
    has ``a``'s shape. CPU tensors of 16/32/64-bit float or int dtypes take the branch-free path
    ``b ^ ((a ^ b) & -mask)`` on integer views; anything else falls back to ``torch.where``.
    """
    if not isinstance(b, torch.Tensor):
        b = torch.full_like(a, b)
    it = _BITS.get(a.dtype)
    if a.device.type != "cpu" or it is None or b.dtype != a.dtype or b.shape != a.shape:
        return torch.where(mask, a, b)
    ai = a.contiguous().view(it)
    bi = b.contiguous().view(it)
    out = torch.bitwise_xor(ai, bi)
    out.bitwise_and_(mask.to(it).neg_())
    out.bitwise_xor_(bi)
    return out.view(a.dtype)
