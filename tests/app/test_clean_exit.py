"""A finished multiprocess run that nobody watches ends at once and cleanly: no viewer left serving (stdout is not a
terminal), nothing Python warns about at shutdown (the resource tracker's "leaked semaphore objects": a worker's
named semaphore, such as tqdm's lock, that the worker did not unlink), and its last line names online3r-view."""

from __future__ import annotations

import pytest

from app import demo
from tests.app.helpers import cli, summary, write_config


@pytest.mark.slow
def test_a_multiprocess_run_ends_at_once_without_warnings(tmp_path):
    if demo.demo_sequence() is None:
        pytest.skip("the bundled demo sequence is not installed")
    doubles = {"tracker": "tests.app.semaphore_doubles", "backend": "tests.app.app_doubles"}
    cfg = write_config(tmp_path / "c.yaml", modules=doubles, tuning="off")
    out = tmp_path / "out"
    r = cli(["--demo", "--max-frames", "6", "--viewer-port", "0", "--out", str(out), "--config", str(cfg)])
    assert r.returncode == 0, r.stderr
    assert "viewer" in summary(out)["roles"]  # the viewer ran, and did not outlive the run
    assert "keeps serving" not in r.stdout
    assert "leaked" not in r.stderr and "resource_tracker" not in r.stderr, r.stderr
    assert "Warning" not in r.stderr and "WARNING" not in r.stderr, r.stderr
    assert r.stdout.splitlines()[-1] == f"online3r: to look at this run again: online3r-view {out}"
