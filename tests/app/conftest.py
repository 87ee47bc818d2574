"""Fixtures of the app tests: a small real sequence (7-Scenes excerpt) and the test-double worker modules."""

from __future__ import annotations

import pytest

DOUBLES = {"tracker": "tests.app.app_doubles", "backend": "tests.app.app_doubles", "tuner": "tests.app.app_doubles"}


@pytest.fixture(scope="session")
def kitchen(shared_dir):
    """The 7-Scenes redkitchen excerpt (250 frames with depth and ground truth)."""
    path = shared_dir / "data" / "7scenes_redkitchen"
    if not path.is_dir():
        pytest.skip("7-Scenes excerpt not in shared/")
    return path
