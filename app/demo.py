"""Where the bundled demo lives: the demo sequence and the demo network, named in this one place.

``--demo`` runs on :data:`DEMO_SEQUENCE` (``app/demo_sequence``, a held-out synthetic TUM-layout sequence written by
``online3r-synth``); the default ``--checkpoint`` is :data:`DEMO_CHECKPOINT` (``model/weights/demo.safetensors``,
exported by ``online3r-train-demo export``). While :data:`DEMO_NETWORK_TRACKS` is False, ``--demo`` without an
explicit ``--checkpoint`` runs the oracle predictor on the demo sequence and says so (the tuner still tunes a prompt
of the demo network).
"""

from __future__ import annotations

from pathlib import Path

REPO_DIR = Path(__file__).resolve().parents[1]
"""The repository (the demo files are package data next to ``app/`` and ``model/``)."""
DEMO_SEQUENCE = REPO_DIR / "app" / "demo_sequence"
"""The bundled demo sequence (a dataset folder readable by ``frontend.sources.open_source``)."""
DEMO_CHECKPOINT = REPO_DIR / "model" / "weights" / "demo.safetensors"
"""The bundled demo network (its config is the ``.json`` beside it)."""
DEMO_NETWORK_TRACKS = False
"""Whether the bundled demo network is good enough to track the demo sequence (training/card_notes.md: not yet).
Set it to True once it is; ``--demo`` then uses the network."""


def demo_sequence() -> Path | None:
    """The demo sequence folder, or None when it is not installed."""
    return DEMO_SEQUENCE if DEMO_SEQUENCE.is_dir() else None


def demo_checkpoint() -> Path | None:
    """The demo network checkpoint, or None when it is not installed."""
    return DEMO_CHECKPOINT if DEMO_CHECKPOINT.is_file() else None
