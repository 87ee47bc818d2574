"""Scoring a run's map against a sequence: Sim(3) alignment from the trajectory, then cloud metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.cli import main
from evaluation.ply import read_ply, write_ply
from evaluation.reconstruction import score_run
from evaluation.run_score import ground_truth_cloud
from evaluation.tum_io import read_tum_matrices, write_tum
from synth.sequence import SynthConfig, generate_sequence


def _sim3():
    S = np.eye(4)
    S[:3, :3] = 0.4 * Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    S[:3, 3] = [1.0, -2.0, 0.5]
    return S


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("score")
    seq = root / "seq"
    generate_sequence(SynthConfig(out=seq, frames=10, seed=5, family="apartment", width=64, height=48,
                                  video=False))
    run = root / "run"
    run.mkdir()
    S = _sim3()  # the run's world = S applied to the ground-truth world
    pts, cols = read_ply(seq / "gt.ply")
    write_ply(run / "map.ply", pts @ S[:3, :3].T + S[:3, 3], cols)
    ts, T = read_tum_matrices(seq / "groundtruth.txt")
    est = np.einsum("ij,njk->nik", S, T)
    est[:, :3, :3] /= 0.4  # rigid rotations, camera centres moved by S
    write_tum(run / "trajectory.txt", ts, est)
    return seq, run


def test_score_run_undoes_the_sim3(synthetic_run):
    seq, run = synthetic_run
    out = score_run(run_dir=run, sequence=seq)
    assert out["accuracy"] < 1e-4 and out["completion"] < 1e-4 and out["chamfer"] < 1e-4
    assert out["alignment_scale"] == pytest.approx(1 / 0.4, rel=1e-6)


def test_recon_cli_with_trajectories(synthetic_run, capsys):
    seq, run = synthetic_run
    args = ["recon", "--gt", str(seq / "gt.ply"), "--est", str(run / "map.ply"), "--json"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["accuracy"] > 0.1  # not aligned
    assert main([*args, "--est-traj", str(run / "trajectory.txt"), "--gt-traj", str(seq / "groundtruth.txt")]) == 0
    assert json.loads(capsys.readouterr().out)["accuracy"] < 1e-4
    assert main([*args, "--est-traj", str(run / "trajectory.txt")]) == 2


def test_ground_truth_cloud_from_7scenes_depth(shared_dir):
    kitchen = shared_dir / "data" / "7scenes_redkitchen"
    pts = ground_truth_cloud(kitchen, frame_step=50, pixel_step=8)
    assert pts.shape[1] == 3 and len(pts) > 1000
    extent = np.ptp(pts, axis=0)
    assert np.all(extent > 0.5) and np.all(extent < 10)  # a kitchen, in metres


def test_missing_files(tmp_path):
    with pytest.raises(ValueError):
        score_run(run_dir=tmp_path, sequence=tmp_path)
