"""Intrinsics and the pinhole projection functions of geometry.camera."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geometry.camera import Intrinsics, camera_rays, depth_to_points, image_pixel_grid, points_to_pixels

K = Intrinsics(100.0, 110.0, 31.5, 23.5, 64, 48)


def test_pixel_grid_convention():
    g = image_pixel_grid(width=4, height=3)
    assert g.shape == (3, 4, 2)
    assert g[2, 1].tolist() == [1.0, 2.0]  # (u, v) = (column, row)


def test_backproject_then_project_round_trip():
    depth = torch.rand(48, 64, dtype=torch.float64) * 4 + 0.5
    pts = depth_to_points(depth, K)
    assert pts.shape == (48, 64, 3)
    torch.testing.assert_close(pts[..., 2], depth)
    uv, z, valid = points_to_pixels(pts, K)
    assert bool(valid.all())
    torch.testing.assert_close(uv, image_pixel_grid(width=64, height=48, dtype=torch.float64))
    torch.testing.assert_close(z, depth)


def test_principal_point_and_rays():
    r = camera_rays(Intrinsics(10.0, 10.0, 2.0, 1.0, 5, 3))
    assert r[1, 2].tolist() == [0.0, 0.0, 1.0]
    assert r[0, 0].tolist() == pytest.approx([-0.2, -0.1, 1.0])


def test_projection_validity():
    pts = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [10.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    uv, z, valid = points_to_pixels(pts, K)
    assert valid.tolist() == [False, True, False, False]
    assert uv[1].tolist() == [31.5, 23.5]
    with pytest.raises(ValueError, match="intrinsics are for"):
        depth_to_points(torch.ones(10, 10), K)


def test_intrinsics_resize_and_crop_unchanged_api():
    r = K.resized(width=128, height=96)
    assert (r.fx, r.cx, r.width) == (200.0, 63.0, 128)
    c = K.cropped(left=2, top=3, width=60, height=40)
    assert (c.cx, c.cy, c.width, c.height) == (29.5, 20.5, 60, 40)
    np.testing.assert_allclose(Intrinsics.from_K(K.K(), width=64, height=48).K(), K.K())
