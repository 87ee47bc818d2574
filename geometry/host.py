"""Tensors leaving torch: the one conversion to numpy (``.detach().cpu().numpy()``).

A CUDA tensor cannot be viewed as a numpy array (``Tensor.numpy`` raises ``TypeError``), and a tensor that
requires grad cannot either; :func:`to_numpy` copies it to host memory first. It is the only way the runtime
packages turn a tensor into a numpy array (``tests/test_no_bare_numpy.py`` rejects a bare ``.numpy()``). On a
CPU tensor that needs no grad it is the zero-copy view ``Tensor.numpy`` gives (the array shares its memory).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["to_numpy"]


def to_numpy(t: Any, *, dtype: np.dtype | type | None = None) -> np.ndarray:
    """``t`` (a tensor on any device, or anything ``np.asarray`` takes) as a numpy array in host memory, cast to
    ``dtype`` when given (no copy when it already is). A CPU tensor without grad shares its memory with the
    result."""
    # the one sanctioned .numpy() (tests/test_no_bare_numpy.py)
    arr = t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
    return arr if dtype is None else arr.astype(dtype, copy=False)
