"""Where the bundled demo lives: the demo sequence and the demo network, named in this one place.

``--demo`` runs on :data:`DEMO_SEQUENCE`; the default ``--checkpoint`` is :data:`DEMO_CHECKPOINT`. Both are package
data added by the training/data work; until the demo network exists, ``--demo`` uses the oracle predictor on the
demo sequence and says so.
"""

from __future__ import annotations

from pathlib import Path

DEMO_DIR = Path(__file__).resolve().parent / "demo_data"
"""Folder of the bundled demo files."""
DEMO_SEQUENCE = DEMO_DIR / "sequence"
"""The bundled demo sequence (a dataset folder readable by ``frontend.sources.open_source``)."""
DEMO_CHECKPOINT = DEMO_DIR / "demo_network.safetensors"
"""The bundled demo network."""


def demo_sequence() -> Path | None:
    """The demo sequence folder, or None when it is not installed."""
    return DEMO_SEQUENCE if DEMO_SEQUENCE.exists() else None


def demo_checkpoint() -> Path | None:
    """The demo network checkpoint, or None when it is not installed."""
    return DEMO_CHECKPOINT if DEMO_CHECKPOINT.is_file() else None
