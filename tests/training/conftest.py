"""Shared fixtures: one tiny pair pool per test session (a few seconds to render)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from training.pool import generate_pool
from training.synth_pairs import SynthSource, synth_pair_config


@pytest.fixture(scope="session")
def tiny_pool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-pair pool at 128x96 from one ``synth`` apartment path (pairs up to 10 frames apart)."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("pool") / "pool"
    generate_pool(folder, capacity=6, pairs=synth_pair_config(), seed=7, synth=SynthSource(max_gap=10))
    return folder
