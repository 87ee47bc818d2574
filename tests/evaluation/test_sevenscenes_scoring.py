"""7-Scenes ground truth is orthonormal to about 1e-3 only: reading and scoring must still work (evo checks SO(3))."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.ply import write_ply
from evaluation.reconstruction import score_run
from evaluation.run_score import ground_truth_cloud
from evaluation.trajectory import evaluate_arrays, nearest_rotation
from evaluation.tum_io import write_tum
from frontend.sources import open_source
from frontend.sources.sevenscenes import read_matrix_file


@pytest.fixture(scope="module")
def kitchen(shared_dir):
    path = shared_dir / "data" / "7scenes_redkitchen"
    if not path.is_dir():
        pytest.skip("7-Scenes redkitchen excerpt not available")
    return path


def _orth_error(R: np.ndarray) -> float:
    return float(np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max())


def test_raw_poses_are_not_orthonormal_but_read_poses_are(kitchen):
    raw = np.stack([read_matrix_file(p, (4, 4)) for p in sorted((kitchen / "seq-01").glob("*.pose.txt"))[:50]])
    assert _orth_error(raw[:, :3, :3]) > 1e-6  # what made evo refuse them
    ts, Ts = open_source(kitchen).ground_truth()
    assert len(ts) >= 50
    assert _orth_error(Ts[:, :3, :3]) < 1e-9
    assert np.all(np.linalg.det(Ts[:, :3, :3]) > 0)
    assert np.abs(Ts[:50, :3, :3] - raw[:, :3, :3]).max() < 1e-2  # only the numerical defect is removed
    assert np.array_equal(Ts[:50, :3, 3], raw[:, :3, 3])


def test_evo_accepts_raw_7scenes_matrices(kitchen):
    raw = np.stack([read_matrix_file(p, (4, 4)) for p in sorted((kitchen / "seq-01").glob("*.pose.txt"))[:40]])
    ts = np.arange(len(raw), dtype=np.float64)
    res = evaluate_arrays(ts, raw, ts, raw, align="sim3")
    assert res.ate_rmse < 1e-6 and res.n_matched == len(raw)


def test_nearest_rotation_removes_scale_and_noise():
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    M = 2.5 * Q + 1e-4 * rng.normal(size=(3, 3))
    R = nearest_rotation(M)
    assert _orth_error(R) < 1e-12 and np.linalg.det(R) > 0
    assert np.abs(R - Q).max() < 1e-3


def test_score_run_on_7scenes(kitchen, tmp_path):
    """A run whose trajectory and map are the ground truth moved by a Sim(3): scoring undoes it (no evo error)."""
    ts, Ts = open_source(kitchen, stride=5).ground_truth()
    raw = np.stack([read_matrix_file(kitchen / "seq-01" / f"frame-{int(t):06d}.pose.txt", (4, 4)) for t in ts])
    gt_pts = ground_truth_cloud(kitchen)  # the cloud score_run builds, so accuracy and completion are ~0
    S = np.eye(4)
    S[:3, :3] = 0.5 * np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float64)
    S[:3, 3] = [0.3, -1.0, 2.0]
    run = tmp_path / "run"
    run.mkdir()
    write_ply(run / "map.ply", gt_pts @ S[:3, :3].T + S[:3, 3], np.full((len(gt_pts), 3), 128, np.uint8))
    est = np.einsum("ij,njk->nik", S, raw)  # raw (not re-orthonormalised) rotations; camera centres moved by S
    est[:, :3, :3] /= 0.5
    write_tum(run / "trajectory.txt", ts, est)
    out = score_run(run_dir=run, sequence=kitchen)
    assert out["alignment_scale"] == pytest.approx(2.0, rel=1e-3)
    assert out["ate_rmse"] < 1e-3
    assert out["accuracy"] < 0.005 and out["completion"] < 0.005
