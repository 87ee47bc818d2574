"""Fixtures of the export tests: one short demo run shared by the session (single process, 12 frames: every third
of the demo's first 36, so about three keyframes, and a stride that ``--frames all`` must read the input again
with), and pycolmap (the ``export`` extra; CI installs it, so there a missing pycolmap fails instead of skipping)."""

from __future__ import annotations

import os

import pytest

from tests.app.helpers import run_app

DEMO_FRAMES = 12
DEMO_STRIDE = 3


@pytest.fixture(scope="session")
def pycolmap():
    """The pycolmap module."""
    if os.environ.get("CI"):
        import pycolmap  # lazy: an optional dependency; CI must have it

        return pycolmap
    return pytest.importorskip("pycolmap")


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """Output folder of ``online3r-app --demo --stride 3 --max-frames 12`` (calibrated, oracle predictor)."""
    out = tmp_path_factory.mktemp("export-demo") / "run"
    code = run_app(["--demo", "--no-viewer", "--single-process", "--max-frames", str(DEMO_FRAMES),
                    "--stride", str(DEMO_STRIDE),
                    "--out", str(out)])
    assert code == 0, (out / "run.log").read_text() if (out / "run.log").exists() else "no run.log"
    return out
