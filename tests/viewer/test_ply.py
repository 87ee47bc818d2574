import numpy as np
import pytest

from viewer import ply
from viewer.errors import ViewerError


def test_binary_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3)).astype(np.float32)
    c = rng.integers(0, 256, size=(500, 3), dtype=np.uint8)
    f = tmp_path / "m.ply"
    f.write_bytes(ply.ply_bytes(p, c))
    p2, c2 = ply.read_ply(f)
    np.testing.assert_array_equal(p2, p)
    np.testing.assert_array_equal(c2, c)


def test_empty_cloud_round_trip(tmp_path):
    f = tmp_path / "e.ply"
    f.write_bytes(ply.ply_bytes(np.zeros((0, 3)), np.zeros((0, 3), np.uint8)))
    p, c = ply.read_ply(f)
    assert p.shape == (0, 3) and c.shape == (0, 3)


def test_ascii_with_extra_properties_and_faces(tmp_path):
    f = tmp_path / "a.ply"
    f.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\n"
                 "property float nx\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 "1 2 3 0\n4 5 6 0\n3 0 1 1\n")
    p, c = ply.read_ply(f)
    np.testing.assert_array_equal(p, [[1, 2, 3], [4, 5, 6]])
    assert c is None


@pytest.mark.parametrize("content,match", [
    (b"hello", "not a PLY"),
    (b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n", "truncated"),  # big-endian files are read (the one reader, evaluation.ply)
    (b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n", "unknown PLY format"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n1234", "truncated"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n", "no x, y, z"),
])
def test_bad_files_raise_clear_errors(tmp_path, content, match):
    f = tmp_path / "bad.ply"
    f.write_bytes(content)
    with pytest.raises(ViewerError, match=match):
        ply.read_ply(f)


def test_missing_file(tmp_path):
    with pytest.raises(ViewerError, match="does not exist"):
        ply.read_ply(tmp_path / "nope.ply")


def test_bad_arrays():
    with pytest.raises(ViewerError):
        ply.ply_bytes(np.zeros((3, 3)), np.zeros((3, 3), np.float32))
