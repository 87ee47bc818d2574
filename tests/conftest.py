"""Shared test fixtures.

The real data and the official-model fixtures live in ``../shared`` beside the checkout (never copied
into the repository). Set ``ONLINE3R_SHARED`` to point elsewhere. Under CI (``CI=true``) a missing
``shared/`` is an error, not a skip, so that no test silently stops checking anything.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# The matcher's default kernels ("auto") are compiled with inductor where a C++ compiler is found: about 5 s of
# torch.compile start-up in every process that tracks, which hundreds of short test runs cannot afford. The suite
# runs the eager kernels unless a test asks for a compiled one by name (tests/frontend/test_compiled.py compares
# inductor's kernels with the eager ones); "auto" itself is tested with this variable unset: resolve_backend with
# monkeypatch, and one app run with every real worker in a process of its own (tests/app/test_real_workers.py; the
# workers of the other app tests fork from a fork server started with this environment). The config-leaves app
# run (tests/app/test_config_leaves.py) uses test-double trackers, which never match.
os.environ.setdefault("ONLINE3R_KERNELS", "eager")
# Runs without --checkpoint look for the official MASt3R checkpoint in ./checkpoints/ and ~/.cache/online3r/
# (app/checkpoints.py): a developer's download there must not turn the suite's runs into ViT-L runs. Naming the
# bundled demo network here keeps them on it; the tests of the search unset it (monkeypatch).
os.environ["ONLINE3R_CHECKPOINT"] = str(REPO_ROOT / "model" / "weights" / "demo.safetensors")


def _shared_dir() -> Path:
    env = os.environ.get("ONLINE3R_SHARED")
    return Path(env) if env else REPO_ROOT.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """Path of the read-only ``shared/`` folder (data, fixtures, research notes)."""
    path = _shared_dir()
    if not path.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"shared data folder not found at {path}; set ONLINE3R_SHARED")
        pytest.skip(f"shared data folder not found at {path}")
    return path
