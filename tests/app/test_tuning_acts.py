"""Tuning acts during the run: on the bundled demo network (single process, default schedule), frames are tracked on
a tuned prompt, and the backend decodes with the versions the tracker uses."""

from __future__ import annotations

import pytest

from app import demo
from tests.app.helpers import run_app, summary


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_demo_network_tracks_on_tuned_prompts_and_the_backend_follows(tmp_path, capfd):
    if demo.demo_sequence() is None or demo.demo_checkpoint() is None:
        pytest.skip("the bundled demo sequence or network is not installed")
    out = tmp_path / "run"
    args = ["--demo", "--checkpoint", str(demo.demo_checkpoint()), "--no-viewer", "--single-process",
            "--tuning", "full", "--max-frames", "12", "--tuning.iters_per_keyframe", "4", "--out", str(out)]
    assert run_app(args) == 0, capfd.readouterr().err
    s = summary(out)
    trk, bk, tu = (s["workers"][r] for r in ("tracker", "backend", "tuner"))
    assert tu["schedule"] == "adaptive" and tu["published"] >= 1 and 1 <= tu["mean_iters"] <= 4
    assert 0 < trk["frames_on_tuned_prompt"] == s["tuning"]["frames_on_tuned_prompt"] < s["frames"]
    assert trk["first_tuned_frame"] is not None and trk["first_tuned_frame"] > 0
    # the backend swapped every version in and decoded its last edges with the tracker's final version
    assert bk["prompt_swaps"] >= 1 and bk["prompts_refused"] == 0
    assert bk["prompt_version"] == trk["prompt_version"] == s["tuning"]["final_prompt_version"]["backend"] >= 1
    assert 1 <= trk["last_frame_prompt_version"] <= trk["prompt_version"]  # the end-of-stream swap adds at most one
