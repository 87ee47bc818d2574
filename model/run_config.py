"""The run's ``model`` section: which network (or the oracle) predicts the pointmaps, on which device."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

PREDICTORS = ("network", "oracle")
MIN_LONG_SIDE, MAX_LONG_SIDE = 64, 1024
"""Range of the long sides ``image_size`` accepts besides 224 (square) and 0 (native)."""


def valid_image_size(size: int | None) -> bool:
    """Whether ``size`` is a network input size: None (automatic), 0 (native), 224 (square) or a long side (a
    multiple of 16 from :data:`MIN_LONG_SIDE` to :data:`MAX_LONG_SIDE`, 512 = MASt3R's)."""
    if size is None or size in (0, 224):
        return True
    return isinstance(size, int) and size % 16 == 0 and MIN_LONG_SIDE <= size <= MAX_LONG_SIDE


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
    """Network input size: 512 (long side; any multiple of 16 from 64 to 1024 is a long side too), 224 (square
    crop), 0 (the source's own size cropped to multiples of 16; for small inputs) or None = automatic: 0 for
    ``--demo``, the demo network's training size (long side 128) when the bundled demo network runs on other input,
    else 512 (MASt3R's)."""
    autocast: Literal["none", "bfloat16", "float16"] = "none"
    """Run the network's encoder and decoders (not its heads, nor a prompt being tuned) under ``torch.autocast`` in
    this dtype: a speed option that changes the predictions (bf16 on a CPU with AVX-512 BF16: a demo pair 0.91x the
    time, pointmaps within 0.3 %; README, Speed). ``none`` = float32 throughout."""
    share_weights: bool = True
    """Load the frozen network once and let the tracker, the backend and the tuner use that one copy of its weights
    (``model.shared_weights``: the same module in one process; shared memory on the CPU or CUDA IPC between worker
    processes). False: each of them loads its own copy of the checkpoint."""

    tf32: bool = True
    """On a CUDA device, let float32 matrix products and convolutions use TF32 tensor cores
    (``torch.backends.cuda.matmul.allow_tf32``, ``torch.backends.cudnn.allow_tf32``; :func:`apply_precision`): the
    speed of Ampere and newer GPUs at a 10-bit mantissa inside the products, float32 everywhere else. No effect on a
    CPU (its results stay the exact float32 ones)."""

    def __post_init__(self) -> None:
        if self.predictor not in PREDICTORS:
            raise ValueError(f"must be one of {', '.join(PREDICTORS)} (--predictor), got {self.predictor!r}")
        if self.autocast not in AUTOCAST:
            raise ValueError(f"autocast must be one of {', '.join(AUTOCAST)}, got {self.autocast!r}")
        if not valid_image_size(self.image_size):
            raise ValueError(f"image_size must be 224 or 512 (or 0 = native size, or another long side: a multiple "
                             f"of 16 from {MIN_LONG_SIDE} to {MAX_LONG_SIDE}), got {self.image_size}")


class DeviceError(ValueError):
    """The requested torch device does not exist on this machine (bad input: exit 2)."""


def resolve_device(name: str | None) -> str:
    """The device ``name`` means on *this* machine: ``auto`` (or None / empty) -> ``cuda`` when available, else
    ``cpu``; any other name is checked (:func:`check_device`) and returned unchanged. Every process resolves its own
    (a remote worker on its own machine). Raises :class:`DeviceError` for a device this machine lacks."""
    if name in (None, "", "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    check_device(str(name))
    return str(name)


def check_device(name: str) -> None:
    """Raise :class:`DeviceError` (one line, naming the device and what to use instead) unless ``name`` is a torch
    device present on this machine: ``cpu``; ``cuda`` / ``cuda:N`` with CUDA available and ``N`` below the GPU count;
    ``mps`` where available. ``auto`` passes."""
    if name in ("", "auto"):
        return
    instead = "use --device cpu or auto"
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise DeviceError(f"--device {name}: not a torch device (cpu, cuda, cuda:N, mps, auto)") from None
    if dev.type == "cpu":
        return
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"--device {name}: CUDA is not available on this machine (torch {torch.__version__}); "
                              f"{instead}")
        n = torch.cuda.device_count()
        if dev.index is not None and dev.index >= n:
            raise DeviceError(f"--device {name}: this machine has {n} CUDA device(s) (cuda:0 to cuda:{n - 1}); "
                              f"{instead}")
        return
    if dev.type == "mps" and torch.backends.mps.is_available():
        return
    raise DeviceError(f"--device {name}: {dev.type} is not available on this machine (torch {torch.__version__}); "
                      f"{instead}")


def apply_precision(m: ModelConfig, device: torch.device | str) -> bool:
    """Set this process's CUDA matmul precision from ``m.tf32`` when ``device`` is a CUDA device (called by each
    process that runs the network on it, before the first product); returns whether TF32 is on. On other devices it
    changes nothing (CPU float32 results are untouched)."""
    if torch.device(device).type != "cuda":
        return False
    torch.backends.cuda.matmul.allow_tf32 = bool(m.tf32)
    torch.backends.cudnn.allow_tf32 = bool(m.tf32)
    return bool(m.tf32)
