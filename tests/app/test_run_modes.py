"""End to end through the CLI: single-process and multiprocess runs agree and write every output."""

from __future__ import annotations

import numpy as np

from app.outputs import read_ply
from tests.app.helpers import run_app, summary, tum_lines, write_config


def _check_outputs(out, n_frames):
    s = summary(out)
    assert s["frames"] == n_frames and s["keyframes"] == (n_frames + 4) // 5
    assert s["exit_code"] == 0 and s["failures"] == []
    assert len(tum_lines(out / "trajectory.txt")) == n_frames
    assert len(tum_lines(out / "keyframes.txt")) == s["keyframes"]
    xyz, rgb = read_ply(out / "map.ply")
    assert len(xyz) == s["map_points"] > 1000 and np.isfinite(xyz).all() and rgb.dtype == np.uint8
    assert len(list((out / "keyframes").glob("*.png"))) == s["keyframes"]
    npz = np.load(sorted((out / "keyframes").glob("*.npz"))[0])
    assert npz["pointmap"].shape[-1] == 3 and npz["conf"].shape == npz["pointmap"].shape[:2]
    assert (out / "run.log").stat().st_size > 0
    assert s["ate_rmse"] < 1e-6 and s["trajectory_length"] > 0  # the double tracks with ground truth
    assert s["workers"]["backend"]["solves"] >= 1
    return s


def test_single_and_multi_process_agree(tmp_path, kitchen, capfd):
    cfg = write_config(tmp_path / "cfg.yaml")
    outs = {}
    for mode in ("single", "multi"):
        out = tmp_path / mode
        args = ["--dataset", str(kitchen), "--max-frames", "12", "--predictor", "oracle", "--no-viewer",
                "--out", str(out), "--config", str(cfg)] + (["--single-process"] if mode == "single" else [])
        code = run_app(args)
        captured = capfd.readouterr()
        assert code == 0, captured.err
        assert "ATE RMSE" in captured.out
        outs[mode] = _check_outputs(out, 12)
    a = np.array(tum_lines(tmp_path / "single" / "trajectory.txt"))
    b = np.array(tum_lines(tmp_path / "multi" / "trajectory.txt"))
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert outs["single"]["mode"] == "single-process" and outs["multi"]["mode"] == "multiprocess"
