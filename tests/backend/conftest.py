"""Backend tests run torch single-threaded: their tensors are small, and on a shared 2-core machine thread
hand-offs cost more than they gain (the previous setting is restored afterwards)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
