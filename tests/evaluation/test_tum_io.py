"""TUM trajectory file I/O."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.tum_io import TrajectoryFileError, matrices_to_poses, poses_to_matrices, read_tum, write_tum


def test_round_trip_matrices_sim3_and_seven(tmp_path):
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec([[0, 0, 0], [0.1, 0.2, 0.3], [3.0, 0, 0]]).as_matrix()
    T[:, :3, 3] = [[1, 2, 3], [4, 5, 6], [-1, 0, 2]]
    ts = np.array([1341847980.722988, 1341847981.72665, 1341847982.730674])
    write_tum(tmp_path / "a.txt", ts, T, header="test\nT_world_cam")
    t2, p2 = read_tum(tmp_path / "a.txt")
    np.testing.assert_array_equal(t2, ts)  # microsecond timestamps survive
    np.testing.assert_allclose(poses_to_matrices(p2), T, atol=1e-8)
    S = T.copy()
    S[:, :3, :3] *= 2.0  # similarity matrices: the scale is dropped
    np.testing.assert_allclose(matrices_to_poses(S), matrices_to_poses(T), atol=1e-12)
    sim3 = np.concatenate([p2, np.full((3, 1), 5.0)], 1)
    write_tum(tmp_path / "b.txt", ts, sim3)
    np.testing.assert_allclose(read_tum(tmp_path / "b.txt")[1], p2, atol=1e-9)
    assert (tmp_path / "a.txt").read_text().startswith("# test\n# T_world_cam\n")


@pytest.mark.parametrize("text,match", [
    ("", "no poses"),
    ("# only a comment\n", "no poses"),
    ("1 2 3\n", "expected 8 values"),
    ("1 2 3 4 x 0 0 1\n", "not a number"),
    ("1 2 3 4 0 0 0 nan\n", "non-finite"),
    ("1 2 3 4 0 0 0 0\n", "zero quaternion"),
])
def test_bad_files(tmp_path, text, match):
    p = tmp_path / "t.txt"
    p.write_text(text)
    with pytest.raises(TrajectoryFileError, match=match):
        read_tum(p)


def test_missing_and_commas(tmp_path):
    with pytest.raises(TrajectoryFileError, match="does not exist"):
        read_tum(tmp_path / "none.txt")
    (tmp_path / "c.txt").write_text("1.0,0,0,0,0,0,0,1\n")
    assert read_tum(tmp_path / "c.txt")[1].shape == (1, 7)
