"""Fixtures of the tuner tests: short real image sequences at tiny resolutions, and the toy network."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.tuner.tuner_frames import load_frames
from tests.tuner.tuner_toynet import ToyNet


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: on the shared 2-core CPU, multi-threaded kernels stall under contention."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def kitchen_small(shared_dir: Path) -> list[torch.Tensor]:
    """16 frames of 7-Scenes redkitchen (every 4th of the stored ones) at 32x32."""
    return load_frames(shared_dir, kind="7scenes", start=0, count=16, stride=4, width=32, height=32)


@pytest.fixture()
def toy() -> ToyNet:
    return ToyNet(dim=16, depth=2, patch=8, seed=0)
