import numpy as np
import pytest

from tests.viewer.conftest import synthetic_keyframe
from viewer import convert
from viewer.errors import ViewerError


def test_keyframes_are_drawn_in_the_world_frame(make_viewer):
    v = make_viewer(conf_percentile=0.0)
    kfs = [synthetic_keyframe(i, scale=1.0 + 0.2 * i) for i in range(3)]
    for kf in kfs:
        v.add_keyframe(kf)
    assert v.scene.keyframe_ids == [0, 1, 2]
    assert v.scene.shown_points() == 3 * 48 * 64
    pts, cols = v.scene.world_points()
    expected = np.concatenate([convert.transform_points(kf.T_world_cam, kf.points_cam.reshape(-1, 3)) for kf in kfs])
    # every drawn world point is one of the expected ones (same set, draw order differs)
    np.testing.assert_allclose(np.sort(pts, axis=0), np.sort(expected, axis=0), atol=1e-4)
    assert cols.dtype == np.uint8 and cols.shape == pts.shape
    # the viser nodes carry the poses: frame (rotation, translation) and cloud (Sim(3) scale)
    node = v.server.scene.get_handle_by_name("/keyframes/2")
    cloud = v.server.scene.get_handle_by_name("/keyframes/2/points")
    p = convert.node_pose(kfs[2].T_world_cam)
    np.testing.assert_allclose(node.wxyz, p.wxyz)
    np.testing.assert_allclose(node.position, p.position)
    assert cloud.scale == pytest.approx(1.4)
    assert v.server.scene.get_handle_by_name("/keyframes/2/frustum") is not None


def test_pose_update_moves_nodes_without_resending_points(make_viewer):
    v = make_viewer(conf_percentile=0.0)
    for i in range(2):
        v.add_keyframe(synthetic_keyframe(i))
    cloud = v.server.scene.get_handle_by_name("/keyframes/1/points")
    before = np.array(cloud.points)
    T = v.scene.keyframe_pose(1)
    T2 = T.copy()
    T2[:3] += [0.0, 1.0, 0.0]
    T2[7] = 2.0
    assert v.set_poses({1: T2, 7: T2}) == 1  # unknown id 7 ignored
    assert v.set_poses({1: T2}) == 0  # unchanged pose: nothing sent
    node = v.server.scene.get_handle_by_name("/keyframes/1")
    np.testing.assert_allclose(node.position, T2[:3])
    assert v.server.scene.get_handle_by_name("/keyframes/1/points") is cloud
    assert cloud.scale == pytest.approx(2.0)
    np.testing.assert_array_equal(cloud.points, before)
    np.testing.assert_allclose(v.scene.keyframe_pose(1), T2)


def test_point_cap_is_respected_as_the_map_grows(make_viewer):
    v = make_viewer(max_points=10_000, conf_percentile=0.0)
    for i in range(8):
        v.add_keyframe(synthetic_keyframe(i))
        assert v.scene.shown_points() <= 10_000
    assert v.scene.shown_points() >= 10_000 // 2
    v.scene.set_max_points(50_000)
    assert v.scene.shown_points() == 8 * 48 * 64


def test_percentile_voxel_colour_and_size_options(make_viewer):
    v = make_viewer(conf_percentile=0.0)
    v.add_keyframe(synthetic_keyframe(0))
    n = v.scene.shown_points()
    v.scene.set_conf_percentile(50.0)
    assert abs(v.scene.shown_points() - n // 2) <= 1
    v.scene.set_voxel_size(0.2)
    assert 0 < v.scene.shown_points() < n // 4
    v.scene.set_voxel_size(0.0)
    v.scene.set_conf_percentile(0.0)
    assert v.scene.shown_points() == n
    cloud = v.server.scene.get_handle_by_name("/keyframes/0/points")
    assert np.all(cloud.colors == synthetic_keyframe(0).rgb[0, 0])
    v.scene.set_colour_mode("confidence")
    assert len(np.unique(cloud.colors, axis=0)) > 10
    v.scene.set_point_size(0.02)
    assert cloud.point_size == pytest.approx(0.02)
    with pytest.raises(ViewerError):
        v.scene.set_colour_mode("rainbow")
    with pytest.raises(ViewerError):
        v.scene.set_conf_percentile(100.0)


def test_replace_update_and_remove_keyframes(make_viewer):
    v = make_viewer(conf_percentile=0.0)
    kf = synthetic_keyframe(0)
    v.add_keyframe(kf)
    pts = kf.points_cam.copy()
    pts[:24] = 0.0  # the top half becomes "no point"
    assert v.scene.update_cloud(0, points_cam=pts, conf=kf.conf)
    assert v.scene.shown_points() == 48 * 64 // 2
    assert not v.scene.update_cloud(5, points_cam=pts, conf=kf.conf)
    with pytest.raises(ViewerError, match="do not match"):
        v.scene.update_cloud(0, points_cam=pts[:10], conf=kf.conf[:10])
    v.add_keyframe(synthetic_keyframe(0, colour=(1, 2, 3)))  # same id: replaced
    assert v.scene.keyframe_ids == [0] and v.scene.shown_points() == 48 * 64
    v.scene.remove_keyframe(0)
    assert v.scene.keyframe_ids == [] and v.scene.shown_points() == 0
    assert v.server.scene.get_handle_by_name("/keyframes/0/points") is None


def test_bad_keyframes_are_refused(make_viewer):
    v = make_viewer()
    kf = synthetic_keyframe(0)
    kf.conf = kf.conf[:10]
    with pytest.raises(ViewerError, match="conf must be"):
        v.add_keyframe(kf)
    kf = synthetic_keyframe(0)
    kf.rgb = kf.rgb.astype(np.float32)
    with pytest.raises(ViewerError, match="rgb must be uint8"):
        v.add_keyframe(kf)


def test_trajectory_current_camera_and_frustum_fov(make_viewer):
    from viewer.state import FrameData

    v = make_viewer()
    kf = synthetic_keyframe(0)
    v.add_keyframe(kf)
    fr = v.server.scene.get_handle_by_name("/keyframes/0/frustum")
    assert fr.fov == pytest.approx(convert.vertical_fov(fy=80.0, height=48))
    assert fr.aspect == pytest.approx(64 / 48)
    for i in range(5):
        T = kf.T_world_cam.copy()
        T[0] += 0.1 * i
        v.set_frame(FrameData(index=i, T_world_cam=T, rgb=kf.rgb))
    traj = v.server.scene.get_handle_by_name("/trajectory")
    assert traj.points.shape == (4, 2, 3)
    cur = v.server.scene.get_handle_by_name("/current")
    assert cur.position[0] == pytest.approx(kf.T_world_cam[0] + 0.4)
    v.set_frame(FrameData(index=5, T_world_cam=None))  # lost: camera hidden, trajectory kept
    assert not cur.visible and traj.points.shape == (4, 2, 3)
    v.set_frame(FrameData(index=3, T_world_cam=kf.T_world_cam))  # an old frame does not extend the path
    assert traj.points.shape == (4, 2, 3)


def test_fov_is_estimated_from_the_pointmap_when_no_focal_is_given(make_viewer):
    v = make_viewer()
    kf = synthetic_keyframe(0)
    kf.fy = None
    v.add_keyframe(kf)
    fr = v.server.scene.get_handle_by_name("/keyframes/0/frustum")
    assert fr.fov == pytest.approx(convert.vertical_fov(fy=80.0, height=48), rel=1e-3)


def test_long_trajectories_are_decimated(make_viewer):
    from viewer.scene import MAX_TRAJECTORY_VERTICES

    v = make_viewer()
    path = np.stack([np.linspace(0, 10, 50_000), np.zeros(50_000), np.zeros(50_000)], axis=1)
    v.set_trajectory(path)
    seg = v.server.scene.get_handle_by_name("/trajectory").points
    assert len(seg) == MAX_TRAJECTORY_VERTICES - 1
    np.testing.assert_allclose(seg[0, 0], path[0], atol=1e-5)
    np.testing.assert_allclose(seg[-1, 1], path[-1], atol=1e-4)
