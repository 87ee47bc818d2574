"""``online3r-eval`` command line: JSON keys, plots, and exit code 2 for bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.cli import main
from evaluation.ply import write_ply
from evaluation.tum_io import read_tum, write_tum


def _files(tmp_path, n=60):
    ts = np.arange(n) * 0.1
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.stack([np.cos(ts), np.sin(ts), 0.1 * ts], 1)
    T[:, :3, :3] = Rotation.from_rotvec(np.stack([0 * ts, ts, 0 * ts], 1)).as_matrix()
    est = T.copy()
    est[:, :3, 3] *= 0.5
    write_tum(tmp_path / "gt.txt", ts, T)
    write_tum(tmp_path / "est.txt", ts, est)
    return tmp_path / "gt.txt", tmp_path / "est.txt"


def test_ate_json_and_plots(tmp_path, capsys):
    gt, est = _files(tmp_path)
    assert main(["ate", "--gt", str(gt), "--est", str(est), "--json", "--plot", str(tmp_path / "plots")]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg", "scale", "n_matched"):
        assert key in out
    assert out["ate_rmse"] < 1e-6 and out["scale"] == pytest.approx(2.0)
    for p in out["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["ate", "--gt", str(gt), "--est", str(est), "--align", "se3"]) == 0
    assert "ate_rmse" in capsys.readouterr().out


def test_recon_json(tmp_path, capsys):
    u = np.linspace(0, 1, 30)
    x, y = np.meshgrid(u, u)
    plane = np.stack([x.ravel(), y.ravel(), 0 * x.ravel()], 1)
    write_ply(tmp_path / "gt.ply", plane)
    write_ply(tmp_path / "est.ply", plane + [0, 0, 0.1])
    assert main(["recon", "--gt", str(tmp_path / "gt.ply"), "--est", str(tmp_path / "est.ply"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["accuracy"] == pytest.approx(0.1, abs=1e-6) and out["chamfer"] == pytest.approx(0.1, abs=1e-6)
    assert "completion" in out


@pytest.mark.parametrize("make_args", [
    lambda d, gt, est: ["ate", "--gt", str(d / "missing.txt"), "--est", str(est)],
    lambda d, gt, est: ["ate", "--gt", str(gt), "--est", str(d / "bad.txt")],
    lambda d, gt, est: ["ate", "--gt", str(gt), "--est", str(d / "shifted.txt")],
    lambda d, gt, est: ["ate", "--gt", str(gt), "--est", str(est), "--align", "affine"],
    lambda d, gt, est: ["recon", "--gt", str(d / "missing.ply"), "--est", str(d / "missing.ply")],
    lambda d, gt, est: ["recon", "--gt", str(gt), "--est", str(gt)],
    lambda d, gt, est: ["bogus"],
])
def test_bad_input_exit_2(tmp_path, capsys, make_args):
    gt, est = _files(tmp_path)
    (tmp_path / "bad.txt").write_text("0 1 2 3\n")
    ts, poses = read_tum(est)
    write_tum(tmp_path / "shifted.txt", ts + 1000, poses)
    try:
        code = main(make_args(tmp_path, gt, est))
    except SystemExit as e:  # argparse errors
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert "error" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
