"""Fixtures for the model tests: the official tiny fixture network and its reference outputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import model


@pytest.fixture(autouse=True)
def _one_thread():
    """Run model tests on one thread: on the shared 2-core CPU, 2-thread kernels stall under contention (10x)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def tiny_dir(shared_dir: Path) -> Path:
    """``shared/fixtures/mast3r_tiny`` (official-format checkpoint + official outputs)."""
    return shared_dir / "fixtures" / "mast3r_tiny"


@pytest.fixture(scope="session")
def ref(tiny_dir: Path) -> dict[str, np.ndarray]:
    """The fixture's reference arrays."""
    with np.load(tiny_dir / "reference.npz") as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def tiny_net(tiny_dir: Path) -> model.MASt3R:
    """The fixture network in float32 (do not mutate)."""
    return model.load_checkpoint(tiny_dir / "checkpoint.pth")


@pytest.fixture(scope="session")
def tiny_net64(tiny_dir: Path) -> model.MASt3R:
    """The fixture network in float64 (do not mutate)."""
    return model.load_checkpoint(tiny_dir / "checkpoint.pth", dtype=torch.float64)


@pytest.fixture(scope="session")
def small_net() -> model.MASt3R:
    """A randomly initialised ``test-small`` network (seeded)."""
    torch.manual_seed(0)
    net = model.MASt3R(model.get_preset("test-small"))
    with torch.no_grad():
        for p in net.parameters():  # non-trivial biases and norms so that wiring errors show
            p.add_(0.05 * torch.randn_like(p))
    return net


def rel_err(a: torch.Tensor | np.ndarray, b: np.ndarray) -> float:
    """``max|a - b| / max|b|``."""
    a = a.detach().double().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.abs(a - b).max() / np.abs(b).max())
