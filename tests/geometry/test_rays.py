"""Pixel grids, safe normalisation, depth backprojection and ray-constraining."""

from __future__ import annotations

import pytest
import torch

from geometry.camera import Intrinsics
from geometry.rays import backproject_depth, constrain_to_rays, pixel_grid, pixel_rays, safe_normalize

K = Intrinsics(fx=50.0, fy=60.0, cx=3.5, cy=2.0, width=8, height=5)


def test_pixel_grid_is_row_major():
    g = pixel_grid(height=5, width=8)
    assert g.shape == (40, 2)
    n = 3 + 8 * 2  # u = 3, v = 2
    assert g[n].tolist() == [3.0, 2.0]
    with pytest.raises(ValueError, match="positive"):
        pixel_grid(height=0, width=3)


def test_safe_normalize_zero_point():
    X = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 4.0]])
    r, n = safe_normalize(X)
    assert torch.equal(r[0], torch.zeros(3)) and n[0] == 0
    torch.testing.assert_close(r[1], torch.tensor([0.6, 0.0, 0.8]))
    assert torch.isfinite(r).all()


def test_backproject_and_constrain():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(5, 8, generator=g, dtype=torch.float64) + 1.0
    X = backproject_depth(depth, K)
    assert X.shape == (40, 3)
    torch.testing.assert_close(X[:, 2], depth.reshape(-1))
    uv = pixel_grid(height=5, width=8, dtype=torch.float64)
    torch.testing.assert_close(K.fx * X[:, 0] / X[:, 2] + K.cx, uv[:, 0])
    torch.testing.assert_close(K.fy * X[:, 1] / X[:, 2] + K.cy, uv[:, 1])
    # Perturbing points off their rays and constraining them back keeps only depth.
    Y = X + 0.01 * torch.randn(X.shape, generator=g, dtype=torch.float64)
    Z = constrain_to_rays(Y, K)
    torch.testing.assert_close(Z[:, 2], Y[:, 2])
    torch.testing.assert_close(Z / Z[:, 2:], pixel_rays(K, dtype=torch.float64))
    with pytest.raises(ValueError, match="pixels"):
        constrain_to_rays(Y[:10], K)
