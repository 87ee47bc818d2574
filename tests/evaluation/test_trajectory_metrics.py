"""ATE / RPE: hand-built cases with known answers, and agreement with ``evo_ape tum GT EST -as``."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.trajectory import TrajectoryEvalError, evaluate_arrays, evaluate_files
from evaluation.tum_io import write_tum

REPO = Path(__file__).resolve().parents[2]


def _loop_trajectory(n=400, seed=0):
    """A smooth hand-held-like loop: T_world_cam [n, 4, 4] and timestamps [n] (30 Hz)."""
    s = np.linspace(0, 2 * np.pi, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.stack([2 * np.cos(s), 0.3 * np.sin(3 * s), 1.5 * np.sin(s)], 1)
    T[:, :3, :3] = Rotation.from_rotvec(np.stack([0.1 * np.sin(2 * s), s, 0.05 * np.cos(s)], 1)).as_matrix()
    return 1000.0 + np.arange(n) / 30.0, T


def _similar_copy(T, *, scale, noise, seed=1):
    """est = S^-1 (gt) with per-position Gaussian noise of std ``noise`` per axis added in the gt frame."""
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec([0.4, -0.8, 1.9]).as_matrix()
    t = np.array([3.0, -1.0, 0.5])
    noisy = T.copy()
    eps = rng.normal(0.0, noise, (len(T), 3))
    noisy[:, :3, 3] += eps
    est = noisy.copy()
    # p_est = (R^T (p - t)) / scale ; orientation R^T R_gt
    est[:, :3, 3] = ((noisy[:, :3, 3] - t) @ R) / scale
    est[:, :3, :3] = R.T @ noisy[:, :3, :3]
    return est, eps


def test_scaled_rotated_noisy_copy_gives_the_noise_rmse():
    ts, T = _loop_trajectory(n=2000)
    est, eps = _similar_copy(T, scale=0.37, noise=0.02)
    res = evaluate_arrays(ts, T, ts, est, align="sim3")
    injected = float(np.sqrt(np.mean(np.sum(eps ** 2, 1))))
    assert res.n_matched == 2000
    assert res.ate_rmse == pytest.approx(injected, rel=0.02)
    assert res.scale == pytest.approx(0.37, rel=1e-3)  # estimate units -> ground-truth units
    # noise-free: exact
    clean, _ = _similar_copy(T, scale=0.37, noise=0.0)
    r0 = evaluate_arrays(ts, T, ts, clean)
    assert r0.ate_rmse < 1e-9 and r0.rpe_trans_rmse < 1e-9 and r0.rpe_rot_rmse_deg < 1e-4


def test_se3_alignment_cannot_fix_scale():
    ts, T = _loop_trajectory()
    clean, _ = _similar_copy(T, scale=1.0, noise=0.0)
    assert evaluate_arrays(ts, T, ts, clean, align="se3").ate_rmse < 1e-9
    half, _ = _similar_copy(T, scale=2.0, noise=0.0)
    assert evaluate_arrays(ts, T, ts, half, align="se3").ate_rmse > 0.3
    assert evaluate_arrays(ts, T, ts, half, align="sim3").ate_rmse < 1e-9
    none = evaluate_arrays(ts, T, ts, clean, align="none")
    assert none.ate_rmse > 1.0 and none.scale == 1.0


def test_rpe_known_answer():
    ts, T = _loop_trajectory(n=100)
    est = T.copy()
    est[50:, :3, 3] += np.array([0.1, 0.0, 0.0])  # one jump of 10 cm between poses 49 and 50
    res = evaluate_arrays(ts, T, ts, est, align="none")
    # 99 relative pairs, one with an error of 0.1 m expressed in the camera frame (norm preserved)
    assert res.rpe_trans_rmse == pytest.approx(np.sqrt(0.1 ** 2 / 99), rel=1e-6)


def test_association_keyframes_only_and_errors():
    ts, T = _loop_trajectory()
    keep = np.arange(0, len(ts), 7)
    est, _ = _similar_copy(T, scale=0.5, noise=0.0)
    res = evaluate_arrays(ts, T, ts[keep] + 0.004, est[keep])  # within the 0.01 tolerance
    assert res.n_matched == len(keep) and res.ate_rmse < 0.02
    with pytest.raises(TrajectoryEvalError, match="match"):
        evaluate_arrays(ts, T, ts + 100.0, est)
    with pytest.raises(TrajectoryEvalError, match="align must be"):
        evaluate_arrays(ts, T, ts, est, align="affine")


def _evo_ape_rmse(gt: Path, est: Path, home: Path, *extra: str) -> float:
    exe = Path(sys.executable).with_name("evo_ape")
    env = {**os.environ, "HOME": str(home), "MPLBACKEND": "Agg"}
    out = subprocess.run([str(exe), "tum", str(gt), str(est), *extra], capture_output=True, text=True, env=env,
                         timeout=120, check=True).stdout
    m = re.search(r"rmse\s+([0-9.eE+-]+)", out)
    assert m, out
    return float(m.group(1))


@pytest.mark.skipif(not Path(sys.executable).with_name("evo_ape").exists(), reason="evo_ape not installed")
def test_agrees_with_evo_ape_cli(tmp_path):
    ts, T = _loop_trajectory(n=300)
    est, _ = _similar_copy(T, scale=0.6, noise=0.03, seed=4)
    keep = np.sort(np.random.default_rng(0).choice(len(ts), 120, replace=False))
    gt_file, est_file = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_tum(gt_file, ts, T)
    write_tum(est_file, ts[keep] + 0.002, est[keep])
    ref_sim3 = _evo_ape_rmse(gt_file, est_file, tmp_path, "-as")
    ref_se3 = _evo_ape_rmse(gt_file, est_file, tmp_path, "-a")
    ours = evaluate_files(gt_file, est_file, align="sim3")
    assert ours.ate_rmse == pytest.approx(ref_sim3, rel=1e-5, abs=1e-7)
    assert evaluate_files(gt_file, est_file, align="se3").ate_rmse == pytest.approx(ref_se3, rel=1e-5, abs=1e-7)
    # and through our CLI
    env = {**os.environ, "HOME": str(tmp_path), "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, "-m", "evaluation.cli", "ate", "--gt", str(gt_file), "--est",
                          str(est_file), "--json"], capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["ate_rmse"] == pytest.approx(ref_sim3, rel=1e-5, abs=1e-7)
