"""What the tuner needs from the network (the model package's API), and helpers to keep it frozen.

The tuner only ever calls ``encode(img, prompt=P)`` and ``decode(feat1, feat2)`` (so that K^l, which enters all
three forward passes of one iteration, is encoded once), reads ``View.pts3d`` ``[B, H, W, 3]`` (view 1: in view 1's
camera frame) and ``View.conf`` ``[B, H, W]``, and creates the zero prompt with ``new_prompt(n_tokens)``
(``[n_enc_layers, n_tokens, dim]``). Images are ``[B, 3, H, W]`` floats in ``[-1, 1]``.
"""

from __future__ import annotations

import hashlib
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from geometry.host import to_numpy


@runtime_checkable
class PromptableNet(Protocol):
    """The subset of ``model.MASt3R`` the tuner uses."""

    def encode(self, img: Tensor, *, prompt: Tensor | None = None) -> Any:
        """Encode images ``[B, 3, H, W]`` with an optional prompt ``[L, N, D]``; returns opaque features."""
        ...

    def decode(self, feat1: Any, feat2: Any) -> tuple[Any, Any]:
        """Decode two encoded views into two ``View`` objects (``pts3d``, ``conf`` ...)."""
        ...

    def new_prompt(self, n_tokens: int | None = None) -> Tensor:
        """The zero prompt ``[n_enc_layers, n_tokens, dim]`` in the network's dtype and device (None = the
        network's own token count)."""
        ...

    def parameters(self) -> Any:
        """The network's parameters (``torch.nn.Module.parameters``)."""
        ...


def freeze(net: torch.nn.Module) -> None:
    """Freeze every network parameter (``requires_grad=False``) and switch to eval mode. Values are untouched."""
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)


def parameter_digest(net: torch.nn.Module) -> str:
    """SHA-256 over the names, dtypes, shapes and raw bytes of all parameters and buffers: equal digests mean the
    network is bitwise unchanged."""
    h = hashlib.sha256()
    for name, t in list(net.named_parameters()) + list(net.named_buffers()):
        data = t.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(data.dtype).encode())
        h.update(str(tuple(data.shape)).encode())
        h.update(to_numpy(data.reshape(-1).view(torch.uint8)).tobytes() if data.numel() else b"")
    return h.hexdigest()
