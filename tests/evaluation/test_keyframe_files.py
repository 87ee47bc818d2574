import numpy as np
import pytest

from evaluation.keyframe_files import KeyframeFileError, keyframe_paths, read_keyframe_file, write_keyframe_files


def _keyframe(h=6, w=8, seed=0):
    rng = np.random.default_rng(seed)
    return dict(rgb=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                pointmap=rng.normal(size=(h, w, 3)).astype(np.float32),
                conf=rng.uniform(1, 3, (h, w)).astype(np.float32),
                T_world_cam=np.array([0.1, -0.2, 0.3, 0, 0, np.sin(0.2), np.cos(0.2), 1.5]))


def test_written_files_read_back_equal(tmp_path):
    kf = _keyframe()
    write_keyframe_files(tmp_path, 7, timestamp=12.5, frame_index=42, **kf)
    write_keyframe_files(tmp_path, 3, timestamp=1.0, frame_index=9, **_keyframe(seed=1))
    (tmp_path / "notes.npz").write_bytes(b"")  # not a keyframe file: not listed
    assert [p.name for p in keyframe_paths(tmp_path)] == ["000003.npz", "000007.npz"]
    f = read_keyframe_file(tmp_path / "000007.npz")
    assert (f.kf_id, f.frame_index, f.timestamp) == (7, 42, 12.5)
    np.testing.assert_array_equal(f.rgb, kf["rgb"])  # RGB in, RGB out (the PNG holds BGR)
    np.testing.assert_array_equal(f.pointmap, kf["pointmap"])
    np.testing.assert_array_equal(f.conf, kf["conf"])
    np.testing.assert_array_equal(f.T_world_cam, kf["T_world_cam"])
    assert keyframe_paths(tmp_path / "absent") == []


def test_missing_image_and_old_matrix_pose(tmp_path):
    kf = _keyframe()
    kf["T_world_cam"] = np.eye(4)
    write_keyframe_files(tmp_path, 0, timestamp=0.0, frame_index=0, **kf)
    (tmp_path / "000000.png").unlink()
    f = read_keyframe_file(tmp_path / "000000.npz")
    assert f.rgb is None and f.T_world_cam.shape == (16,)


def test_bad_files_name_the_file_and_the_fault(tmp_path):
    (tmp_path / "000000.npz").write_bytes(b"garbage")
    with pytest.raises(KeyframeFileError, match="cannot read keyframe file .*000000.npz"):
        read_keyframe_file(tmp_path / "000000.npz")
    np.savez(tmp_path / "000001.npz", pointmap=np.zeros((2, 2, 3), np.float32))
    with pytest.raises(KeyframeFileError, match=r"lacks \['conf', 'T_world_cam'\]"):
        read_keyframe_file(tmp_path / "000001.npz")
    np.savez(tmp_path / "000002.npz", pointmap=np.zeros((2, 2, 3), np.float32), conf=np.zeros((3, 2), np.float32),
             T_world_cam=np.zeros(8))
    with pytest.raises(KeyframeFileError, match="unexpected shapes"):
        read_keyframe_file(tmp_path / "000002.npz")
