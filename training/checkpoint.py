"""Resumable training checkpoints (``last.pt``) and the export of bundled weights.

A training checkpoint is a ``torch.save`` of plain containers and tensors only (read back with
``torch.load(weights_only=True)``)::

    {"format": "online3r-train", "version": 1, "model_config": {...}, "model": state_dict,
     "optimizer": optimizer state, "step": int, "pairs_seen": int, "wall_s": float,
     "rng": ByteTensor (the batch-sampling generator), "train_config": JSON str, "history": JSON str}

It is written to a temporary file and renamed, so an interrupted write never corrupts the previous one.
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import torch

from model.checkpoint import save_checkpoint
from model.network import MASt3R

FORMAT = "online3r-train"
VERSION = 1


class TrainCheckpointError(ValueError):
    """A training checkpoint is missing, unreadable or of another format."""


def save_train_checkpoint(path: str | Path, *, net: MASt3R, optimizer: torch.optim.Optimizer, step: int,
                          pairs_seen: int, wall_s: float, rng: torch.Generator, train_config: dict,
                          history: list[dict]) -> Path:
    """Atomically write a resumable checkpoint to ``path``; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {"format": FORMAT, "version": VERSION, "model_config": net.config.to_dict(),
             "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
             "optimizer": optimizer.state_dict(), "step": int(step), "pairs_seen": int(pairs_seen),
             "wall_s": float(wall_s), "rng": rng.get_state(), "train_config": json.dumps(train_config),
             "history": json.dumps(history)}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_train_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint written by :func:`save_train_checkpoint` (weights-only unpickling)."""
    path = Path(path)
    if not path.is_file():
        raise TrainCheckpointError(f"training checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a user-facing error
        raise TrainCheckpointError(f"{path} is not a readable training checkpoint ({exc})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != VERSION:
        raise TrainCheckpointError(f"{path} is not an online3r training checkpoint of version {VERSION}")
    state["history"] = json.loads(state["history"])
    state["train_config"] = json.loads(state["train_config"])
    return state


def export_weights(net: MASt3R, path: str | Path, *, half: bool = True, extra: dict | None = None
                   ) -> tuple[Path, Path]:
    """Write ``net`` as an Online3R checkpoint (``.safetensors`` + ``.json``), float16 by default.

    ``extra`` is merged into the JSON under ``"training"`` (steps, pairs seen, recipe), which the model loader
    ignores. Returns the two paths.
    """
    out = copy.deepcopy(net).cpu()
    if half:
        out = out.half()
    weights, meta_path = save_checkpoint(out, path)
    if extra:
        meta = json.loads(meta_path.read_text())
        meta["training"] = extra
        meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    return weights, meta_path
