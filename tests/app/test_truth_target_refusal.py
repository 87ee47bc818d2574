"""``--tuning.target ground_truth`` (the tuner's diagnostic upper bound) is refused before anything starts when the
input has no ground-truth depth (exit 2, one message, no traceback)."""

from __future__ import annotations

import pytest

from app import demo
from app.config import RunConfig
from frontend.ingest import wants_ground_truth
from tests.app.helpers import run_app
from tuner.objective import NO_TRUTH


def test_ground_truth_target_without_depth_is_exit_2(tmp_path, capfd):
    seq = demo.demo_sequence()
    if seq is None or demo.demo_checkpoint() is None:
        pytest.skip("the bundled demo sequence or network is not installed")
    video = seq / "video.mp4"  # the demo's frames without their depth
    code = run_app(["--video", str(video), "--checkpoint", str(demo.demo_checkpoint()), "--no-viewer",
                    "--single-process", "--tuning.target", "ground_truth", "--out", str(tmp_path / "out")])
    err = capfd.readouterr().err
    assert code == 2, err
    assert NO_TRUTH in err and "no depth" in err and "Traceback" not in err


def test_the_ground_truth_target_makes_ingestion_send_depth():
    cfg = RunConfig()
    assert not wants_ground_truth(cfg)  # a network run with the default target sends no ground truth
    cfg.tuning = type(cfg.tuning)(target="ground_truth")
    assert wants_ground_truth(cfg)
