"""Saving and loading prompts as safetensors files (``--prompt FILE`` starts a run from a saved prompt).

File layout: one tensor named ``prompt`` ``[n_enc_layers, n_tokens, dim]``; string metadata ``format``
(``online3r-prompt-1``), ``version`` (the prompt version it was saved at) and any caller-supplied fields.
Writes are atomic (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor

from model.errors import PromptError
from model.prompt_version import PromptVersion
from model.prompts import check_prompt

FILE_FORMAT = "online3r-prompt-1"
"""Value of the ``format`` metadata field."""
TENSOR_KEY = "prompt"
"""Name of the prompt tensor inside the file."""


def save_prompt(path: str | os.PathLike[str], v: PromptVersion, *, metadata: dict[str, str] | None = None) -> Path:
    """Write version ``v`` to ``path`` (parent folders are created). Returns the path written."""
    check_prompt(v.prompt, finite=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {str(k): str(x) for k, x in (metadata or {}).items()}
    meta.update({"format": FILE_FORMAT, "version": str(v.version),
                 "kf_id": "" if v.kf_id is None else str(v.kf_id)})
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file({TENSOR_KEY: v.prompt.detach().cpu().contiguous()}, tmp, metadata=meta)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_prompt(path: str | os.PathLike[str], *, like: Tensor | None = None,
                device: torch.device | str = "cpu") -> PromptVersion:
    """Read a prompt file written by ``save_prompt``.

    Args:
        path: the ``.safetensors`` file.
        like: the network's zero prompt; when given, the shape must match and the result takes its dtype and
            device.
        device: target device when ``like`` is None.

    Returns:
        A ``PromptVersion`` with the saved version number (the tuner continues numbering from it).

    Raises:
        PromptError: missing or unreadable file, no ``prompt`` tensor, wrong shape, non-finite values.
    """
    path = Path(path)
    if not path.is_file():
        raise PromptError(f"prompt file {path} does not exist; pass a file written by a previous run "
                         f"(its outputs hold prompt.safetensors)")
    try:
        tensors = load_file(str(path), device="cpu")
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise PromptError(f"cannot read prompt file {path}: {e}; is it a safetensors file?") from e
    if TENSOR_KEY not in tensors:
        raise PromptError(f"prompt file {path} has no tensor named {TENSOR_KEY!r} (found {sorted(tensors)})")
    prompt = tensors[TENSOR_KEY]
    check_prompt(prompt, like=like, finite=True)
    prompt = prompt.to(dtype=like.dtype, device=like.device) if like is not None else prompt.to(device)
    try:
        version = int(meta.get("version", "0"))
        kf = meta.get("kf_id", "")
        kf_id = int(kf) if kf else None
    except ValueError as e:
        raise PromptError(f"prompt file {path} has malformed metadata {meta}") from e
    return PromptVersion(version=max(version, 0), prompt=prompt, kf_id=kf_id)
