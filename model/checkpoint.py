"""Reading and writing network checkpoints.

Two formats:
- **official** (``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth``): a ``torch.save`` of
  ``{'model': state_dict, 'args': argparse.Namespace}``. Read with ``torch.load(weights_only=True)`` and only
  ``argparse.Namespace`` allow-listed; the architecture comes from ``args.model``, parsed with :mod:`ast`
  (:mod:`model.official_args`). Other top-level keys (``epoch``, ...) are ignored.
- **ours** (small trained networks): ``NAME.safetensors`` (weights, no alias entries) plus ``NAME.json`` beside it
  (``{"format": "online3r-mast3r", "format_version": 1, "config": {...}}``).

Loading is strict: missing, unexpected or mis-shaped keys raise :class:`CheckpointError` naming them. The
official state dict's alias entries (``scratch.layer_rn.N`` = ``scratch.layer{N+1}_rn``) are accepted but not
required; a checkpoint without ``dec_blocks2`` gets a copy of ``dec_blocks`` (DUSt3R-era files).
"""

from __future__ import annotations

import argparse
import json
import pickle
import re
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from model.config import MASt3RConfig
from model.errors import CheckpointError, ConfigError, ModelInputError
from model.network import MASt3R
from model.official_args import config_from_official, parse_model_string

FORMAT_NAME = "online3r-mast3r"
FORMAT_VERSION = 1
_ZIP_MAGIC = b"PK\x03\x04"
_MAX_LISTED = 8


def _names(keys: list[str]) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:_MAX_LISTED])
    return shown + (f" ... ({len(keys) - _MAX_LISTED} more)" if len(keys) > _MAX_LISTED else "")


def _check_file(path: Path) -> bytes:
    if not path.exists():
        raise CheckpointError(f"checkpoint file not found: {path}")
    if path.is_dir():
        raise CheckpointError(f"checkpoint path {path} is a directory; pass the .pth or .safetensors file")
    with path.open("rb") as fh:
        head = fh.read(16)
    if not head:
        raise CheckpointError(f"checkpoint file {path} is empty")
    return head


def _read_official(path: Path, head: bytes) -> tuple[MASt3RConfig, dict[str, Tensor]]:
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=head.startswith(_ZIP_MAGIC))
    except Exception as exc:  # torch.load raises many types (UnpicklingError, RuntimeError, KeyError, EOFError...)
        text = str(exc).strip()
        first = text.splitlines()[0] if text else type(exc).__name__
        if "Weights only load failed" in text and "Unsupported global" in text:
            match = re.search(r"GLOBAL (\S+) was not an allowed global", text)
            what = match.group(1) if match else "a Python object"
            raise CheckpointError(f"{path} is not a safe checkpoint: a weights-only load refused it because it "
                                  f"contains {what}; only tensors and argparse.Namespace are allowed") from None
        match = re.search(r"GLOBAL (\S+)", text)
        if isinstance(exc, pickle.UnpicklingError) and "Weights only load failed" in text and match:
            # torch's weights-only unpickler blocked a GLOBAL of a module such as os / posix / builtins: the pickle
            # would call that function on load, i.e. run code
            raise CheckpointError(f"{path} was refused: loading it would execute code (it calls {match.group(1)}); "
                                  "a checkpoint holds only tensors and argparse.Namespace. Do not load it; get the "
                                  "checkpoint from its official source") from None
        if head.startswith(_ZIP_MAGIC):
            raise CheckpointError(f"{path} is truncated or corrupt (the zip archive cannot be read: {first[:120]}); "
                                  "download it again") from None
        detail = f"{type(exc).__name__}: {first[:120]}"
        if "Weights only load failed" in text:
            detail = "unreadable pickle data"
        raise CheckpointError(f"{path} is not a PyTorch checkpoint ({detail})") from None
    if not isinstance(ckpt, Mapping) or "model" not in ckpt or "args" not in ckpt:
        keys = list(ckpt)[:8] if isinstance(ckpt, Mapping) else type(ckpt).__name__
        raise CheckpointError(f"{path} is not an official MASt3R checkpoint: expected a dict with 'model' and "
                              f"'args', got {keys}")
    args = ckpt["args"]
    model_string = args.get("model") if isinstance(args, Mapping) else getattr(args, "model", None)
    if model_string is None:
        raise CheckpointError(f"{path}: checkpoint 'args' has no 'model' constructor string")
    cfg = config_from_official(parse_model_string(model_string))
    state = ckpt["model"]
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{path}: checkpoint 'model' must be a state dict, got {type(state).__name__}")
    return cfg, dict(state)


def _read_ours(path: Path) -> tuple[MASt3RConfig, dict[str, Tensor]]:
    meta_path = path.with_suffix(".json")
    if not meta_path.is_file():
        raise CheckpointError(f"{path}: its config file {meta_path} is missing (an Online3R checkpoint is a "
                              ".safetensors file plus a .json file with the same name)")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{meta_path} is not valid JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME or "config" not in meta:
        raise CheckpointError(f"{meta_path} is not an Online3R model config (expected format {FORMAT_NAME!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{meta_path} has format_version {meta.get('format_version')!r}; this code reads "
                              f"version {FORMAT_VERSION}")
    try:
        cfg = MASt3RConfig.from_dict(meta["config"])
    except ConfigError as exc:
        raise CheckpointError(f"{meta_path}: {exc}") from None
    try:
        state = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is truncated or not a safetensors file ({exc})") from None
    return cfg, state


def read_checkpoint(path: str | Path) -> tuple[MASt3RConfig, dict[str, Tensor]]:
    """The config and raw state dict of a checkpoint file of either format (no network is built)."""
    path = Path(path)
    head = _check_file(path)
    if path.suffix == ".safetensors":
        return _read_ours(path)
    return _read_official(path, head)


def _alias_map(net: MASt3R) -> dict[str, str]:
    """``{alias key: canonical key}`` for parameters registered twice (the DPT ``scratch.layer_rn`` list)."""
    first: dict[int, str] = {}
    aliases: dict[str, str] = {}
    for name, param in net.named_parameters(remove_duplicate=False):
        if id(param) in first:
            aliases[name] = first[id(param)]
        else:
            first[id(param)] = name
    return aliases


def normalise_state_dict(net: MASt3R, state: Mapping[str, object]) -> dict[str, Tensor]:
    """Check ``state`` against ``net`` strictly and return a complete state dict (aliases filled in).

    Raises :class:`CheckpointError` naming non-tensor, non-float, missing, unexpected or mis-shaped entries.
    """
    bad_type = [k for k, v in state.items() if not isinstance(v, Tensor)]
    if bad_type:
        raise CheckpointError(f"checkpoint entries are not tensors: {_names(bad_type)}")
    non_float = [f"{k} ({v.dtype})" for k, v in state.items() if not v.is_floating_point()]  # type: ignore[union-attr]
    if non_float:
        raise CheckpointError(f"checkpoint has non-float weights: {_names(non_float)}")
    sd: dict[str, Tensor] = dict(state)  # type: ignore[arg-type]
    if not any(k.startswith("dec_blocks2.") for k in sd):
        sd.update({"dec_blocks2." + k[len("dec_blocks."):]: v for k, v in list(sd.items())
                   if k.startswith("dec_blocks.")})
    expected = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    aliases = _alias_map(net)
    for alias, canonical in aliases.items():
        if alias in sd and canonical in sd:
            a, c = sd[alias], sd[canonical]
            if a.shape != c.shape or not torch.equal(a, c):
                raise CheckpointError(f"checkpoint entry {alias} should be the same tensor as {canonical} but "
                                      "differs")
        elif alias in sd:
            sd[canonical] = sd[alias]
        elif canonical in sd:
            sd[alias] = sd[canonical]
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys: {_names(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_names(unexpected)}")
        raise CheckpointError("checkpoint does not match the network architecture its config describes; "
                              + "; ".join(parts))
    wrong = [f"{k} {tuple(sd[k].shape)} (expected {shape})" for k, shape in expected.items()
             if tuple(sd[k].shape) != shape]
    if wrong:
        raise CheckpointError(f"checkpoint has wrong architecture: mis-shaped entries {_names(wrong)}")
    return sd


def build_network(cfg: MASt3RConfig, state: Mapping[str, object], *, device: torch.device | str = "cpu",
                  dtype: torch.dtype = torch.float32) -> MASt3R:
    """A frozen, eval-mode network with ``state`` loaded strictly (built on ``meta``, so no double allocation)."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ModelInputError(f"dtype must be a floating torch dtype, got {dtype!r}")
    with torch.device("meta"):
        net = MASt3R(cfg)
    sd = normalise_state_dict(net, state)
    sd = {k: v.to(dtype=dtype).contiguous() for k, v in sd.items()}
    net.load_state_dict(sd, strict=True, assign=True)
    net = net.to(device=device).optimise_layout()
    net.requires_grad_(False)
    return net.eval()


def load_checkpoint(path: str | Path, *, device: torch.device | str = "cpu",
                    dtype: torch.dtype = torch.float32) -> MASt3R:
    """Load a network from an official ``.pth`` or an Online3R ``.safetensors`` checkpoint.

    Raises :class:`CheckpointError` for a missing file, a file that is not a checkpoint, a truncated file, a
    wrong architecture (missing/unexpected/mis-shaped keys) or non-float weights.
    """
    cfg, state = read_checkpoint(path)
    return build_network(cfg, state, device=device, dtype=dtype)


def save_checkpoint(net: MASt3R, path: str | Path) -> tuple[Path, Path]:
    """Write ``net`` as ``path`` (``.safetensors``, aliases dropped) plus its ``.json`` config; returns both."""
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"an Online3R checkpoint path must end in .safetensors, got {path}")
    aliases = _alias_map(net)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in net.state_dict().items() if k not in aliases}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata={"format": FORMAT_NAME})
    meta_path = path.with_suffix(".json")
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "config": net.config.to_dict()}
    meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    return path, meta_path
