"""Umeyama alignment."""

from __future__ import annotations

import pytest
import torch
from scipy.spatial.transform import Rotation

from geometry import sim3
from geometry.align import alignment_residuals, umeyama, umeyama_sim3


def _case(n=50, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(n, 3, generator=g, dtype=dtype)
    R = torch.tensor(Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix(), dtype=dtype)
    t = torch.tensor([1.0, -2.0, 0.5], dtype=dtype)
    s = torch.tensor(2.5, dtype=dtype)
    return src, s * src @ R.T + t, R, t, s


def test_exact_recovery():
    src, dst, R, t, s = _case()
    R2, t2, s2 = umeyama(src, dst)
    torch.testing.assert_close(R2, R)
    torch.testing.assert_close(t2, t)
    torch.testing.assert_close(s2, s)
    assert alignment_residuals(src, dst, R2, t2, s2).max() < 1e-10


def test_without_scale_and_sim3_layout():
    src, dst, R, t, _ = _case()
    dst1 = src @ R.T + t
    R2, t2, s2 = umeyama(src, dst1, with_scale=False)
    torch.testing.assert_close(R2, R)
    assert float(s2) == 1.0
    T = umeyama_sim3(src, dst)
    assert T.shape == (8,)
    torch.testing.assert_close(sim3.act(T, src), dst)


def test_reflection_is_not_returned():
    src, _, _, _, _ = _case()
    mirrored = src * torch.tensor([1.0, 1.0, -1.0], dtype=src.dtype)
    R, _, _ = umeyama(src, mirrored)
    assert torch.linalg.det(R) == pytest.approx(1.0)


def test_weights_and_batches():
    src, dst, R, t, s = _case()
    bad = dst.clone()
    bad[:5] += 10.0  # outliers with zero weight do not matter
    w = torch.ones(50, dtype=src.dtype)
    w[:5] = 0
    R2, t2, s2 = umeyama(src, bad, weights=w)
    torch.testing.assert_close(R2, R)
    torch.testing.assert_close(s2, s)
    Rb, tb, sb = umeyama(torch.stack([src, src]), torch.stack([dst, dst]))
    assert Rb.shape == (2, 3, 3) and tb.shape == (2, 3) and sb.shape == (2,)
    f32 = umeyama(src.float(), dst.float())[0]
    assert f32.dtype == torch.float32


def test_bad_input():
    src, dst, *_ = _case()
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(src[:2], dst[:2])
    with pytest.raises(ValueError, match="must both be"):
        umeyama(src, dst[:10])
    line = torch.linspace(0, 1, 10, dtype=torch.float64)[:, None] * torch.tensor([[1.0, 2.0, 3.0]],
                                                                              dtype=torch.float64)
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(line, line + 1)
    with pytest.raises(ValueError, match="non-negative"):
        umeyama(src, dst, weights=-torch.ones(50, dtype=src.dtype))
