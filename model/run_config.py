"""The run's ``model`` section: which network (or the oracle) predicts the pointmaps, on which device."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

PREDICTORS = ("network", "oracle")
AUTOCAST: dict[str, torch.dtype | None] = {"none": None, "bfloat16": torch.bfloat16, "float16": torch.float16}
"""``ModelConfig.autocast`` -> the dtype of ``model.MASt3R.set_autocast``."""


@dataclass
class ModelConfig:
    """The network and the predictor (read by the tracker, the backend and the tuner)."""

    checkpoint: str | None = None
    """MASt3R checkpoint (``.pth`` / ``.safetensors``); None = the bundled demo network."""
    predictor: Literal["network", "oracle"] = "network"
    """``network`` (MASt3R) or ``oracle`` (ground-truth depth and poses of the source; for testing)."""
    device: str = "auto"
    """Torch device: ``auto`` (cuda if available, else cpu), ``cpu``, ``cuda``, ``cuda:1``, ..."""
    prompt: str | None = None
    """Initial visual prompt (``.safetensors`` written by a previous run)."""
    image_size: int | None = None
    """Network input size: 512 (long side), 224 (square crop), 0 (the source's own size cropped to multiples of 16;
    for small inputs) or None = automatic (0 for ``--demo``, whose network was trained at the demo's size, else
    512)."""
    autocast: Literal["none", "bfloat16", "float16"] = "none"
    """Run the network's encoder and decoders (not its heads, nor a prompt being tuned) under ``torch.autocast`` in
    this dtype: a speed option that changes the predictions (bf16 on a CPU with AVX-512 BF16: a demo pair 0.91x the
    time, pointmaps within 0.3 %; README, Speed). ``none`` = float32 throughout."""
    share_weights: bool = True
    """Load the frozen network once and let the tracker, the backend and the tuner use that one copy of its weights
    (``model.shared_weights``: the same module in one process; shared memory on the CPU or CUDA IPC between worker
    processes). False: each of them loads its own copy of the checkpoint."""

    def __post_init__(self) -> None:
        if self.predictor not in PREDICTORS:
            raise ValueError(f"must be one of {', '.join(PREDICTORS)} (--predictor), got {self.predictor!r}")
        if self.autocast not in AUTOCAST:
            raise ValueError(f"autocast must be one of {', '.join(AUTOCAST)}, got {self.autocast!r}")
        if self.image_size not in (None, 0, 224, 512):
            raise ValueError(f"image_size must be 224 or 512 (or 0 = native size), got {self.image_size}")


def resolve_device(name: str | None) -> str:
    """``auto`` (or None / empty) -> ``cuda`` when available, else ``cpu``; any other name unchanged."""
    if name in (None, "", "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    return str(name)
