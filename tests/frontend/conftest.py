"""Frontend test fixtures."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Run frontend tests on one intra-op thread (restored afterwards).

    The frontend's tensors are small in tests; on a shared 2-core machine a second intra-op thread mostly adds
    synchronisation cost.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
