"""Visual prompts (VPT-deep, paper Eq. 1): one ``[n_tokens, D]`` prompt per encoder layer.

A prompt tensor is ``[n_enc_layers, n_tokens, D]``, zero-initialised, shared by every image of a batch. In the
default ``vpt`` mode, prompt i is concatenated in front of the patch tokens before encoder block i and its outputs
are dropped after the block. Prompt tokens sit at RoPE position ``(0, 0)`` and patch positions are shifted by
``+1`` for the prompted encoder (the decoder keeps the unshifted positions). ``t3r`` mode reproduces Test3R's
published insertion (block 0 sees prompt 0, block 1 sees block 0's prompt outputs, block k >= 2 sees prompt
k-1; the last prompt is unused). Prompts never reach the decoder or the heads.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from model.errors import ModelInputError, PromptError


def zeros_prompt(*, n_layers: int, n_tokens: int, dim: int, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32) -> Tensor:
    """A zero prompt ``[n_layers, n_tokens, dim]`` (the VPT/Test3R initialisation)."""
    if not isinstance(n_tokens, int) or n_tokens <= 0:
        raise ModelInputError(f"a prompt needs a positive integer number of tokens, got {n_tokens!r}")
    return torch.zeros(n_layers, n_tokens, dim, device=device, dtype=dtype)


def check_prompt(prompt: Tensor, *, n_layers: int | None = None, dim: int | None = None,
                 device: torch.device | None = None, like: Tensor | None = None, finite: bool = False) -> None:
    """Raise :class:`PromptError` (a ``ModelInputError``) unless ``prompt`` is a floating ``[L, P, D]`` tensor with
    ``P >= 1``, and, when given: ``L == n_layers``, ``D == dim``, on ``device``'s type, of ``like``'s shape; with
    ``finite`` also every value finite (the check of every prompt hand-over, ``model.prompt_version``)."""
    if not isinstance(prompt, Tensor):
        raise PromptError(f"a prompt must be a torch.Tensor, got {type(prompt).__name__}")
    if prompt.ndim != 3 or not prompt.is_floating_point() or prompt.shape[1] == 0:
        raise PromptError(f"a prompt must be a floating tensor of shape [n_enc_layers, n_tokens >= 1, dim], got "
                          f"{prompt.dtype} {tuple(prompt.shape)}")
    if (n_layers is not None and prompt.shape[0] != n_layers) or (dim is not None and prompt.shape[2] != dim):
        raise PromptError(f"prompt must have shape [n_enc_layers={n_layers}, n_tokens, dim={dim}], got "
                          f"{list(prompt.shape)}; make one with net.new_prompt(n_tokens)")
    if like is not None and prompt.shape != like.shape:
        raise PromptError(f"prompt shape {tuple(prompt.shape)} does not match the network's {tuple(like.shape)}; "
                          f"it was saved for another model or token count")
    if device is not None and prompt.device.type != device.type:
        raise PromptError(f"prompt is on {prompt.device} but the network is on {device}; move it with .to()")
    if finite and not bool(torch.isfinite(prompt).all()):
        raise PromptError("prompt holds non-finite values; refusing it")


def prompt_tag(prompt: Tensor | None, version: int | None) -> tuple | None:
    """Identity of the prompt that made some features: None without a prompt, else its version.

    Without an explicit ``version``, the tag is the tensor's storage address and in-place version counter, which
    changes whenever an optimiser updates the prompt in place.
    """
    if prompt is None:
        return None
    if version is not None:
        return ("version", int(version))
    return ("tensor", prompt.data_ptr(), prompt._version)


def run_prompted_blocks(x: Tensor, prompt: Tensor, blocks: list[Callable[[Tensor], Tensor]], *,
                        mode: str) -> Tensor:
    """Run encoder ``blocks`` on patch tokens ``x`` ``[B, N, D]`` with a prompt ``[L, P, D]``.

    Each block is a callable on the full ``[B, P + N, D]`` sequence (positions already bound). Returns the patch
    tokens ``[B, N, D]`` after the last block (prompt outputs dropped).
    """
    b = x.shape[0]
    n_prompt = prompt.shape[1]
    prompt = prompt.to(x.dtype)

    def expand(i: int) -> Tensor:
        return prompt[i].unsqueeze(0).expand(b, -1, -1)

    if mode == "vpt":
        for i, block in enumerate(blocks):
            x = block(torch.cat((expand(i), x), dim=1))[:, n_prompt:]
        return x
    seq = torch.cat((expand(0), x), dim=1)
    last = len(blocks) - 1
    for i, block in enumerate(blocks):
        seq = block(seq)
        if 1 <= i <= last - 1:
            seq = torch.cat((expand(i), seq[:, n_prompt:]), dim=1)
    return seq[:, n_prompt:]
