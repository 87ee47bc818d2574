"""Accuracy / Completion / Chamfer on analytic shapes, and PLY I/O."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.ply import PlyError, PlyWriter, read_ply, write_ply
from evaluation.reconstruction import reconstruction_metrics


def _plane(n=120, z=0.0, extent=2.0):
    u = np.linspace(-extent / 2, extent / 2, n)
    x, y = np.meshgrid(u, u)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def test_plane_against_shifted_plane_gives_the_shift():
    gt = _plane()
    m = reconstruction_metrics(_plane(z=0.05), gt)
    assert m.accuracy == pytest.approx(0.05, abs=1e-9)
    assert m.completion == pytest.approx(0.05, abs=1e-9)
    assert m.chamfer == pytest.approx(0.05, abs=1e-9)
    assert m.accuracy_inliers == 1.0 and m.n_gt == gt.shape[0]


def test_partial_estimate_completion_and_outliers():
    gt = _plane(n=101, extent=2.0)
    half = gt[gt[:, 0] <= 0]  # exact points, half the plane
    m = reconstruction_metrics(half, gt)
    assert m.accuracy == pytest.approx(0.0, abs=1e-12)
    # each missing ground-truth point at x > 0 is x away from the half plane; those beyond 0.5 m are discarded
    x = gt[:, 0]
    d = np.where(x > 0, x, 0.0)
    keep = d <= 0.5
    assert m.completion == pytest.approx(d[keep].mean(), rel=1e-9)
    assert m.completion_inliers == pytest.approx(keep.mean())
    far = np.vstack([half, [[0.0, 0.0, 10.0]]])  # an outlier 10 m away: discarded from accuracy
    m2 = reconstruction_metrics(far, gt)
    assert m2.accuracy == pytest.approx(0.0, abs=1e-12) and m2.accuracy_inliers < 1.0
    m3 = reconstruction_metrics(far, gt, threshold=20.0)
    assert m3.accuracy == pytest.approx(10.0 / len(far), rel=1e-9)


def test_sphere_radius_shift():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    m = reconstruction_metrics(1.1 * v, v)  # concentric spheres 0.1 apart: both means are ~0.1
    assert m.accuracy == pytest.approx(0.1, abs=0.01) and m.completion == pytest.approx(0.1, abs=0.01)


def test_bad_clouds():
    with pytest.raises(ValueError, match="no finite points"):
        reconstruction_metrics(np.full((3, 3), np.nan), _plane())
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        reconstruction_metrics(np.zeros((3, 2)), _plane())
    with pytest.raises(ValueError, match="threshold"):
        reconstruction_metrics(_plane(), _plane(), threshold=0)


def test_ply_round_trip_and_ascii(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    cols = np.random.default_rng(2).integers(0, 256, (50, 3)).astype(np.uint8)
    write_ply(tmp_path / "a.ply", pts, cols)
    p, c = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(p, pts.astype(np.float64))
    np.testing.assert_array_equal(c, cols)
    write_ply(tmp_path / "b.ply", pts)
    assert read_ply(tmp_path / "b.ply")[1] is None
    (tmp_path / "c.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                                    "property float z\nelement face 0\nproperty list uchar int vertex_indices\n"
                                    "end_header\n1 2 3\n4 5 6\n")
    np.testing.assert_array_equal(read_ply(tmp_path / "c.ply")[0], [[1, 2, 3], [4, 5, 6]])
    (tmp_path / "d.ply").write_bytes((tmp_path / "a.ply").read_bytes()[:-100])
    with pytest.raises(PlyError, match="truncated"):
        read_ply(tmp_path / "d.ply")
    (tmp_path / "e.ply").write_text("hello")
    with pytest.raises(PlyError, match="not a PLY"):
        read_ply(tmp_path / "e.ply")
    with pytest.raises(PlyError, match="does not exist"):
        read_ply(tmp_path / "nope.ply")


def test_far_outliers_give_the_brute_force_figures_and_a_point_at_the_threshold_counts():
    """The bounded neighbour search (only neighbours within the threshold) gives exactly the brute-force metrics:
    far points are outliers, a point at exactly the threshold is an inlier."""
    rng = np.random.default_rng(3)
    gt = np.concatenate([rng.uniform(0.0, 1.0, (400, 3)), [[10.0, 10.0, 10.0]]])
    near = gt[:150] + rng.normal(0.0, 0.02, (150, 3))
    far = rng.normal(0.0, 1.0, (250, 3)) * 1e4  # a third of a bad map, kilometres away
    on_edge = np.array([[10.0, 10.0, 10.5]])  # exactly 0.5 from the lone ground-truth point, and it from it
    est = np.concatenate([near, far, on_edge])

    def brute(q, r):
        return np.sqrt(((q[:, None, :] - r[None, :, :]) ** 2).sum(-1)).min(1)

    m = reconstruction_metrics(est, gt, threshold=0.5)
    d_acc, d_comp = brute(est, gt), brute(gt, est)
    assert m.accuracy_inliers == pytest.approx((d_acc <= 0.5).mean(), abs=0)
    assert m.accuracy == pytest.approx(d_acc[d_acc <= 0.5].mean(), rel=1e-12)
    assert m.completion_inliers == pytest.approx((d_comp <= 0.5).mean(), abs=0)
    assert m.completion == pytest.approx(d_comp[d_comp <= 0.5].mean(), rel=1e-12)
    assert 0.3 < m.accuracy_inliers < 0.5 and d_acc[-1] == 0.5 and d_comp[-1] == 0.5
    assert m.accuracy_inliers == 151 / 401 and m.completion_inliers > (d_comp < 0.5).mean()  # the 0.5 ones count


def test_ply_writer_pieces_equal_the_whole_map(tmp_path):
    """``PlyWriter`` written keyframe by keyframe reads back exactly as ``write_ply`` of the concatenated map (the
    app's map.ply holds one keyframe at a time), empty pieces and an empty file included."""
    rng = np.random.default_rng(0)
    pieces = [(rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8))
              for n in (5, 0, 17, 1)]
    write_ply(tmp_path / "whole.ply", np.concatenate([p for p, _ in pieces]), np.concatenate([c for _, c in pieces]))
    with PlyWriter(tmp_path / "pieces.ply") as w:
        for p, c in pieces:
            w.add(p, c)
    assert w.count == 23
    a, b = read_ply(tmp_path / "whole.ply"), read_ply(tmp_path / "pieces.ply")
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    with PlyWriter(tmp_path / "empty.ply", colors=False):
        pass
    pts, cols = read_ply(tmp_path / "empty.ply")
    assert pts.shape == (0, 3) and cols is None
    with PlyWriter(tmp_path / "x.ply") as w, pytest.raises(ValueError, match="colours"):
        w.add(np.zeros((2, 3)))
