"""A finished multiprocess run leaves nothing behind that Python warns about at shutdown (the resource tracker's
"leaked semaphore objects": a worker's named semaphore, e.g. tqdm's lock, that the worker did not unlink)."""

from __future__ import annotations

import pytest

from app import demo
from tests.app.helpers import cli, write_config


@pytest.mark.slow
def test_multiprocess_run_ends_without_a_resource_tracker_warning(tmp_path):
    if demo.demo_sequence() is None:
        pytest.skip("the bundled demo sequence is not installed")
    doubles = {"tracker": "tests.app.semaphore_doubles", "backend": "tests.app.app_doubles"}
    cfg = write_config(tmp_path / "c.yaml", modules=doubles, tuning="off")
    r = cli(["--demo", "--no-viewer", "--max-frames", "6", "--out", str(tmp_path / "out"), "--config", str(cfg)])
    assert r.returncode == 0, r.stderr
    assert "leaked" not in r.stderr and "resource_tracker" not in r.stderr, r.stderr
    assert "Warning" not in r.stderr, r.stderr
