"""Pinhole projection to pixels + log-depth and its Jacobian."""

from __future__ import annotations

import torch

from geometry.camera import Intrinsics
from geometry.projection import project, project_log_depth_jacobian

K = Intrinsics(fx=500.0, fy=480.0, cx=320.0, cy=240.0, width=640, height=480)


def test_project_and_invalid_depth():
    P = torch.tensor([[0.1, -0.2, 2.0], [0.0, 0.0, -1.0], [1.0, 1.0, 0.0]], dtype=torch.float64)
    uv, valid = project(P, K)
    torch.testing.assert_close(uv[0], torch.tensor([345.0, 192.0], dtype=torch.float64))
    assert valid.tolist() == [True, False, False]
    assert torch.isfinite(uv).all()


def test_jacobian_matches_finite_differences():
    g = torch.Generator().manual_seed(0)
    P = torch.randn(6, 3, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)

    def h(X):
        uv, _ = project(X, K)
        return torch.cat([uv, torch.log(X[:, 2:])], dim=-1)

    J = project_log_depth_jacobian(P, K)
    eps = 1e-6
    for k in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[k] = eps
        torch.testing.assert_close(J[:, :, k], (h(P + d) - h(P - d)) / (2 * eps), atol=1e-5, rtol=1e-7)
    Jbad = project_log_depth_jacobian(torch.tensor([[0.0, 0.0, -1.0]]), K)
    assert torch.equal(Jbad, torch.zeros(1, 3, 3))
