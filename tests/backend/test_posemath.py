"""backend.posemath (NumPy float64 pose arithmetic of the solver) against geometry.sim3."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backend import posemath
from geometry import sim3
from tests.backend.synthetic import random_poses


@pytest.fixture(scope="module")
def poses():
    return random_poses(40, generator=torch.Generator().manual_seed(0), rot=2.5, trans=3.0, log_scale=0.7)


def test_relative_matrices_match_sim3(poses):
    g = torch.Generator().manual_seed(1)
    ii, jj = torch.randint(0, 40, (90,), generator=g), torch.randint(0, 40, (90,), generator=g)
    got = posemath.relative_matrices(poses.numpy(), ii.numpy(), jj.numpy())
    want = sim3.to_matrix(sim3.relative(poses[ii], poses[jj])).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)


def test_inverse_adjoints_match_sim3(poses):
    got = posemath.inverse_adjoints(poses.numpy())
    want = sim3.adjoint(sim3.inverse(poses)).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 1e-2, 0.5, 3.0])
def test_retract_matches_sim3(poses, scale):
    g = torch.Generator().manual_seed(2)
    xi = (torch.rand(40, 7, generator=g, dtype=torch.float64) * 2 - 1) * scale
    xi[::4, 3:6] = 0.0  # pure translation + scale
    xi[1::4, 6] = 0.0  # no scale change
    xi[2::4, :3] = 0.0  # no translation
    got = posemath.retract(poses.numpy(), xi.numpy())
    want = sim3.retract(poses, xi).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, scale))
    np.testing.assert_allclose(np.linalg.norm(got[:, 3:7], axis=1), 1.0, atol=1e-14)


def test_empty_batches():
    T = np.zeros((0, 8))
    assert posemath.retract(T, np.zeros((0, 7))).shape == (0, 8)
    assert posemath.inverse_adjoints(T).shape == (0, 7, 7)
