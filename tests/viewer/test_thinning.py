import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from viewer import thinning
from viewer.errors import ViewerError


def _cloud(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, size=(n, 3)).astype(np.float32), rng.uniform(1, 10, size=n).astype(np.float32)


def test_valid_mask_drops_nan_zero_and_unconfident_points():
    p = np.array([[1, 2, 3], [np.nan, 0, 1], [0, 0, 0], [1, 1, 1], [2, 2, 2]], np.float32)
    c = np.array([2, 2, 2, 0, np.inf], np.float32)
    assert thinning.valid_mask(p, c).tolist() == [True, False, False, False, False]
    with pytest.raises(ViewerError):
        thinning.valid_mask(p, c[:3])


def test_confidence_threshold():
    c = np.arange(1, 101, dtype=float)
    assert thinning.confidence_threshold(c, 0.0) == -np.inf
    assert thinning.confidence_threshold(c, 50.0) == pytest.approx(50.5)
    with pytest.raises(ViewerError):
        thinning.confidence_threshold(c, 101.0)


def test_voxel_first_keeps_exactly_one_point_per_occupied_voxel():
    p, _ = _cloud()
    idx = thinning.voxel_first(p, 0.25)
    keys = np.floor(p / 0.25).astype(int)
    assert len(idx) == len(np.unique(keys, axis=0))
    assert len(np.unique(keys[idx], axis=0)) == len(idx)
    assert np.all(np.diff(idx) > 0)
    assert len(thinning.voxel_first(p, 0.0)) == len(p)


def test_select_applies_percentile_voxel_and_cap_in_draw_order():
    p, c = _cloud()
    order = thinning.draw_order(len(p), seed=3)
    all_idx = thinning.select(p, c, order=order, percentile=0.0, voxel=0.0, cap=10**9)
    assert sorted(all_idx.tolist()) == list(range(len(p)))
    half = thinning.select(p, c, order=order, percentile=50.0, voxel=0.0, cap=10**9)
    assert abs(len(half) - len(p) // 2) <= 1
    assert c[half].min() >= np.percentile(c, 50.0)
    capped = thinning.select(p, c, order=order, percentile=50.0, voxel=0.0, cap=100)
    np.testing.assert_array_equal(capped, half[:100])  # nested: a smaller cap keeps a prefix
    vox = thinning.select(p, c, order=order, percentile=0.0, voxel=0.5, cap=10**9)
    assert len(np.unique(np.floor(p[vox] / 0.5), axis=0)) == len(vox) <= 64
    with pytest.raises(ViewerError):
        thinning.select(p, c, order=order[:-1], percentile=0.0, voxel=0.0, cap=10)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 5_000_000), st.integers(0, 5000))
def test_quota_keeps_the_total_within_the_cap(max_points, n):
    q = thinning.per_keyframe_quota(max_points=max_points, n_keyframes=n)
    assert q >= 1
    if n > 0 and max_points >= n:
        assert q * n <= max_points
        assert 2 * q * n > max_points // 2  # not wastefully small
    if n <= 1:
        assert q == max_points


def test_quota_changes_only_logarithmically_often():
    quotas = {thinning.per_keyframe_quota(max_points=600_000, n_keyframes=n) for n in range(1, 1001)}
    assert len(quotas) <= 11
