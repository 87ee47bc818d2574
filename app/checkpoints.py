"""Which network checkpoint a run uses, and where it was found.

``--checkpoint FILE`` wins. Without it, a run that needs a network looks for the official MASt3R checkpoint
(:data:`OFFICIAL_NAME`) in this order:

1. ``$ONLINE3R_CHECKPOINT`` (any checkpoint file; a name that does not exist is an error, exit 2);
2. ``checkpoints/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth`` relative to the current folder (where the
   MASt3R and MASt3R-SLAM instructions download it);
3. ``~/.cache/online3r/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth``.

Found nothing: the bundled demo network (``app.demo.DEMO_CHECKPOINT``), a small network trained on synthetic
rooms at its own input size (:func:`demo_input_size`, recorded in its ``.json``), which cannot reconstruct real
footage; :func:`fallback_warning` says so in the run's first lines. ``--demo`` runs keep the bundled network (the
demo is self-contained). The choice is recorded in ``summary.json`` (``checkpoint``: path, kind, found).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from app import demo
from app.lifecycle import BadInput

OFFICIAL_NAME = "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth"
"""File name of the official MASt3R checkpoint (ViT-L encoder, 512 px, metric; about 2.75 GB)."""
OFFICIAL_URL = f"https://download.europe.naverlabs.com/ComputerVision/MASt3R/{OFFICIAL_NAME}"
"""Where the official checkpoint is downloaded from (the link of the naver/mast3r README)."""
ENV_VAR = "ONLINE3R_CHECKPOINT"
"""Environment variable naming a checkpoint file to use when no ``--checkpoint`` is given."""
CWD_PLACE = Path("checkpoints") / OFFICIAL_NAME
"""The official checkpoint relative to the current folder."""
CACHE_DIR = Path("~") / ".cache" / "online3r"
"""The user's cache folder searched for :data:`OFFICIAL_NAME` (``~`` expanded at search time)."""

Kind = Literal["official", "ours", "demo"]


@dataclass(frozen=True)
class CheckpointChoice:
    """The checkpoint of a run (``summary.json`` ``checkpoint``)."""

    path: str
    """The file, absolute."""
    kind: Kind
    """``official`` (a MASt3R ``.pth``), ``ours`` (an Online3R ``.safetensors`` plus ``.json``) or ``demo`` (the
    bundled demo network)."""
    found: str
    """How it was chosen: ``--checkpoint``, ``$ONLINE3R_CHECKPOINT``, ``./checkpoints/``, ``~/.cache/online3r/`` or
    ``bundled`` (nothing found, or a ``--demo`` run)."""

    def to_dict(self) -> dict[str, str]:
        """Plain data for ``summary.json``."""
        return asdict(self)

    def line(self) -> str:
        """One line for the log and the console."""
        what = {"official": "MASt3R checkpoint", "ours": "Online3R checkpoint", "demo": "bundled demo network"}
        return f"network: {what[self.kind]} {self.path} ({self.found})"


def kind_of(path: str | Path) -> Kind:
    """The kind of a checkpoint file, by its name (the loader checks the content)."""
    p = Path(path).resolve()
    if p == demo.DEMO_CHECKPOINT.resolve():
        return "demo"
    return "ours" if p.suffix == ".safetensors" else "official"


def search_places() -> list[tuple[str, Path]]:
    """``(how, path)`` of the places searched for the official checkpoint after ``$ONLINE3R_CHECKPOINT``."""
    return [("./checkpoints/", Path.cwd() / CWD_PLACE), ("~/.cache/online3r/", CACHE_DIR.expanduser() / OFFICIAL_NAME)]


def find_checkpoint() -> CheckpointChoice | None:
    """The checkpoint to use when no ``--checkpoint`` is given, or None when none is found. Raises
    :class:`~app.lifecycle.BadInput` when ``$ONLINE3R_CHECKPOINT`` names a file that does not exist."""
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        p = Path(env).expanduser()
        if not p.is_file():
            raise BadInput(f"{ENV_VAR}={env} does not name a checkpoint file; point it at the MASt3R checkpoint "
                           f"({OFFICIAL_NAME}) or unset it")
        return CheckpointChoice(str(p.resolve()), kind_of(p), f"${ENV_VAR}")
    for how, p in search_places():
        if p.is_file():
            return CheckpointChoice(str(p.resolve()), "official", how)
    return None


def bundled() -> CheckpointChoice | None:
    """The bundled demo network as the run's checkpoint, or None when it is not installed."""
    ck = demo.demo_checkpoint()
    return None if ck is None else CheckpointChoice(str(ck.resolve()), "demo", "bundled")


def demo_input_size() -> tuple[int, int]:
    """``(width, height)`` the bundled demo network was trained at (its ``.json``: ``training.input``); 128x96 when
    the file does not record it."""
    try:
        meta = json.loads(demo.DEMO_CHECKPOINT.with_suffix(".json").read_text())
        size = meta["training"]["input"]
        return int(size["width"]), int(size["height"])
    except (OSError, ValueError, KeyError, TypeError):
        return 128, 96


def fallback_warning() -> list[str]:
    """The first lines of a run on the user's own input when no checkpoint was found: what the bundled network is,
    the official checkpoint's name and where to get it."""
    w, h = demo_input_size()
    return [
        f"WARNING: no MASt3R checkpoint found, so this run uses the bundled DEMO network: a small network trained on "
        f"synthetic rooms at {w}x{h} that will not reconstruct real footage. For real footage use the official "
        f"checkpoint {OFFICIAL_NAME}",
        f"  download it (2.75 GB) from {OFFICIAL_URL} into ./checkpoints/ or ~/.cache/online3r/ (found there "
        f"automatically), or set {ENV_VAR}=FILE or pass --checkpoint FILE",
        f"  running the demo network at its own size ({w}x{h} for 4:3 input) meanwhile",
    ]


__all__ = ["CACHE_DIR", "CWD_PLACE", "ENV_VAR", "OFFICIAL_NAME", "OFFICIAL_URL", "CheckpointChoice",
           "bundled", "demo_input_size", "fallback_warning", "find_checkpoint", "kind_of", "search_places"]
