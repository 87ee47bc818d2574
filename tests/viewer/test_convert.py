import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viewer import convert
from viewer.errors import ViewerError


def _sim3_matrix(rng, scale):
    M = np.eye(4)
    M[:3, :3] = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix() * scale
    M[:3, 3] = rng.normal(size=3)
    return M


@pytest.mark.parametrize("scale", [0.3, 1.0, 2.5])
def test_pose_from_matrix_and_transform_agree_with_the_matrix(scale):
    rng = np.random.default_rng(1)
    for _ in range(20):
        M = _sim3_matrix(rng, scale)
        T = convert.pose_from_matrix(M)
        assert T.shape == (8,)
        assert np.isclose(T[7], scale)
        assert np.isclose(np.linalg.norm(T[3:7]), 1.0)
        p = rng.normal(size=(50, 3))
        expected = p @ M[:3, :3].T + M[:3, 3]
        np.testing.assert_allclose(convert.transform_points(T, p), expected, atol=1e-5)


def test_node_pose_matches_scipy_quaternion_order():
    q_xyzw = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_quat()
    T = np.concatenate([[1.0, 2.0, 3.0], q_xyzw, [1.7]])
    p = convert.node_pose(T)
    np.testing.assert_allclose(p.wxyz, [q_xyzw[3], *q_xyzw[:3]])
    np.testing.assert_allclose(p.position, [1, 2, 3])
    assert p.scale == pytest.approx(1.7)
    np.testing.assert_allclose(convert.rotation_matrix(p.wxyz), Rotation.from_quat(q_xyzw).as_matrix(), atol=1e-12)


def test_pose_from_matrix_handles_rotations_near_180_degrees():
    for axis in np.eye(3):
        M = np.eye(4)
        M[:3, :3] = Rotation.from_rotvec(axis * (np.pi - 1e-4)).as_matrix()
        T = convert.pose_from_matrix(M)
        np.testing.assert_allclose(convert.rotation_matrix(convert.node_pose(T).wxyz), M[:3, :3], atol=1e-9)


@pytest.mark.parametrize("bad", [np.zeros(7), np.r_[0, 0, 0, 0, 0, 0, 0, 1.0], np.r_[0, 0, 0, 0, 0, 0, 1, -1.0],
                                 np.r_[np.nan, 0, 0, 0, 0, 0, 1, 1.0]])
def test_node_pose_rejects_bad_poses(bad):
    with pytest.raises(ViewerError):
        convert.node_pose(bad)


def test_pose_from_matrix_rejects_reflections():
    M = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ViewerError, match="determinant"):
        convert.pose_from_matrix(M)


def test_vertical_fov():
    assert convert.vertical_fov(fy=240.0, height=480) == pytest.approx(np.pi / 2)
    with pytest.raises(ViewerError):
        convert.vertical_fov(fy=0.0, height=480)


def test_resize_longest_shrinks_but_never_enlarges():
    img = np.zeros((480, 640, 3), np.uint8)
    assert convert.resize_longest(img, 128).shape == (96, 128, 3)
    assert convert.resize_longest(img, 1000).shape == (480, 640, 3)
    with pytest.raises(ViewerError):
        convert.resize_longest(np.zeros((4, 4), np.uint8), 2)


def test_confidence_colours_ramp_is_monotonic_in_brightness():
    conf = np.linspace(1.0, 50.0, 200)
    rgb = convert.confidence_colours(conf).astype(float)
    brightness = rgb.sum(axis=1)
    assert rgb.shape == (200, 3)
    assert np.all(np.diff(brightness) >= -2)  # non-decreasing up to per-channel rounding
    assert brightness[-1] > brightness[0] + 200
    assert convert.confidence_colours(np.zeros(0)).shape == (0, 3)


def test_polyline_segments():
    p = np.arange(12, dtype=float).reshape(4, 3)
    seg = convert.polyline_segments(p)
    assert seg.shape == (3, 2, 3)
    np.testing.assert_array_equal(seg[1], p[1:3])
    assert convert.polyline_segments(p[:1]).shape == (0, 2, 3)
