"""Shared fixtures: one tiny pair pool per test session (a few seconds to render)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from training.pairs import PairConfig
from training.pool import generate_pool
from training.scenes import SceneConfig


@pytest.fixture(scope="session")
def tiny_pool(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-pair training-family pool at 128x96."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("pool") / "pool"
    generate_pool(folder, capacity=6, scene=SceneConfig(), pairs=PairConfig(), seed=7)
    return folder
