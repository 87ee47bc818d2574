"""The fast matching kernels against their straightforward reference implementations (same results)."""

from __future__ import annotations

import pytest
import torch

from frontend.config import MatchingConfig
from frontend.kernels import select
from frontend.matching import (
    _projective_match_reference,
    _refine_matches_reference,
    _sample,
    match,
    projective_match,
    ray_image,
    refine_matches,
)
from frontend.synthetic import camera_points, default_intrinsics, fourier_descriptors
from geometry import sim3
from geometry.rays import safe_normalize
from tests.frontend.near_ties import refinement_ties, rounding_sensitive

TOL_PX = 1e-3
"""Pixels two float32 projective matchers may differ by on a lane that is not a near tie (the round-off of a pixel
coordinate, ~1e-5 at 96 px, carried through ten LM iterations; measured at most 3e-4)."""


def _near_pixel_edge(uv: torch.Tensor) -> torch.Tensor:
    """Lanes within ``TOL_PX`` of an integer pixel boundary, where round-off may change the truncated pixel (not on
    it: a coordinate clamped to the border is that integer in every implementation)."""
    d = (uv - uv.round()).abs()
    return ((d > 0) & (d < TOL_PX)).any(-1)


def _two_views(W: int, H: int, dtype: torch.dtype = torch.float32):
    K = default_intrinsics(W, H)
    T1 = sim3.identity(dtype=torch.float64)
    T2 = sim3.exp(torch.tensor([0.06, -0.02, 0.02, 0.02, 0.04, -0.01, 0.0], dtype=torch.float64))
    X1, X2 = camera_points(K, T1), camera_points(K, T2)
    X21 = sim3.act(sim3.relative(T1, T2), X2)
    D1 = fourier_descriptors(sim3.act(T1, X1), wavelength=1.0)
    D2 = fourier_descriptors(sim3.act(T2, X2), wavelength=1.0)
    return (X1.to(dtype).reshape(1, H, W, 3), X21.to(dtype).reshape(1, H, W, 3), D1.to(dtype).reshape(1, H, W, -1),
            D2.to(dtype).reshape(1, H * W, -1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_select_is_where_bit_for_bit(dtype):
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 50, generator=g).to(dtype)
    b = torch.randn(3, 50, generator=g).to(dtype)
    a[0, :4] = torch.tensor([float("nan"), float("inf"), -0.0, -float("inf")], dtype=dtype)
    b[1, :3] = torch.tensor([float("nan"), -0.0, 0.0], dtype=dtype)
    m = torch.rand(3, 50, generator=g) > 0.5
    for mask in (m, m[:1].expand(3, 50), m[0]):
        ref = torch.where(mask, a, b)
        out = select(mask, a, b)
        assert out.dtype == dtype and torch.equal(out.view(torch.int8), ref.view(torch.int8))
    assert torch.equal(select(m, a, 1.5).view(torch.int8), torch.where(m, a, torch.full_like(a, 1.5)).view(torch.int8))
    ai = torch.randint(-9, 9, (40,), generator=g)
    assert torch.equal(select(m[0, :40], ai, ai * 3), torch.where(m[0, :40], ai, ai * 3))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projective_match_equals_reference(dtype):
    W, H = 96, 72
    X11, X21, _, _ = _two_views(W, H, dtype)
    rays9 = ray_image(X11)
    tg, _ = safe_normalize(X21.reshape(1, -1, 3))
    g = torch.Generator().manual_seed(2)
    # warm starts anywhere, incl. outside the clamp box, so that rejections, clamping and damping all happen
    uv0 = (torch.rand(1, H * W, 2, generator=g, dtype=torch.float64) * torch.tensor([W + 4.0, H + 4.0]) - 2).to(dtype)
    for it in (1, 10):
        uv_a, conv_a = projective_match(rays9, tg, uv0, max_iter=it)
        uv_b, conv_b = _projective_match_reference(rays9, tg, uv0, max_iter=it)
        if dtype == torch.float64:  # the same algorithm: equal up to round-off
            torch.testing.assert_close(uv_a, uv_b, rtol=0, atol=1e-9)
            assert torch.equal(conv_a, conv_b) and torch.equal(uv_a.long(), uv_b.long())
        else:
            # float32: the two forms round the ray norms differently (how depends on the CPU's vector code: equal on
            # an AVX-512 Intel machine, not on an AVX2 AMD one), which can flip an accept-if-better test at a near
            # tie and send that lane down another LM path. Those lanes are the ones whose answer moves when the
            # inputs change by one float32 ulp (or run in float64): only they may differ; every other lane agrees
            # to TOL_PX, with the same converged flag and the same integer pixel
            def ref(r, t, u, it=it):
                return _projective_match_reference(r, t, u, max_iter=it)

            _, _, tie = rounding_sensitive(ref, rays9, tg, uv0, tol_px=TOL_PX)
            tie = tie | _near_pixel_edge(uv_b)
            assert tie.float().mean().item() < 0.01, tie.float().mean().item()  # the allowance stays narrow
            far = (uv_a - uv_b).abs().amax(-1)
            assert (far[~tie] <= TOL_PX).all(), (far[~tie].max().item(), (~tie & (far > TOL_PX)).nonzero()[:5])
            assert torch.equal(conv_a[~tie], conv_b[~tie])
            assert torch.equal(uv_a.long()[~tie], uv_b.long()[~tie])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projective_match_zero_points_equal_reference(dtype):
    """A view-1 image with zero points (rows 0-3: ray 0, no NaN): lanes aiming at real rays give the reference's
    result exactly; in float64 every lane does (in float32 the lanes whose target is a zero ray, where every
    pixel ties, may round their way to another LM path, see above)."""
    X = torch.zeros(1, 8, 9, 3, dtype=dtype)
    X[0, 4:, :, 2] = 2.0
    X[0, 4:, :, 0] = torch.linspace(-1, 1, 9)
    rays9 = ray_image(X)
    tg, _ = safe_normalize(X.reshape(1, -1, 3).flip(1))
    uv0 = torch.stack([torch.arange(72) % 9, torch.arange(72) // 9], -1)[None].to(dtype)
    a = projective_match(rays9, tg, uv0)
    b = _projective_match_reference(rays9, tg, uv0)
    assert torch.isfinite(a[0]).all() and torch.equal(a[1], b[1])
    real_targets = slice(0, 36)  # the targets are flipped: lanes 36.. aim at the zero points' (zero) rays
    assert torch.equal(a[0][:, real_targets], b[0][:, real_targets])
    if dtype == torch.float64:
        assert torch.equal(a[0], b[0])
    # the other lanes aim at a zero ray, which every pixel matches equally well (all of them tie): their answers may
    # differ, but only between pixels of equal cost (the cost |r - t|² evaluated in float64)
    img = rays9.double().permute(0, 3, 1, 2)
    cost = [((safe_normalize(_sample(img, uv.double(), 9, 8)[..., :3])[0] - tg.double()) ** 2).sum(-1)
            for uv in (a[0], b[0])]
    torch.testing.assert_close(cost[0], cost[1], rtol=0, atol=1e-6)
    assert ((a[0] >= 1) & (a[0] <= a[0].new_tensor([7.0, 6.0]))).all()  # inside the clamp box


@pytest.mark.parametrize("radius,dilation_max,chunk", [(3, 5, 1000), (3, 5, 1 << 20), (2, 3, 77), (1, 1, 13)])
def test_refinement_equals_reference_random(radius, dilation_max, chunk):
    g = torch.Generator().manual_seed(5)
    B, Hh, Ww, Fd = 2, 23, 31, 24
    D11 = torch.nn.functional.normalize(torch.randn(B, Hh, Ww, Fd, generator=g), dim=-1)
    D21 = torch.nn.functional.normalize(torch.randn(B, Hh * Ww, Fd, generator=g), dim=-1)
    D21[:, :7] = -D11.reshape(B, -1, Fd)[:, :7]  # no positive score nearby: the start stays
    idx = torch.randint(0, Hh * Ww, (B, Hh * Ww), generator=g)
    idx[:, :4] = torch.tensor([0, Ww - 1, Hh * Ww - Ww, Hh * Ww - 1])  # corners: most candidates outside
    ours = refine_matches(D11, D21, idx, radius=radius, dilation_max=dilation_max, chunk=chunk)
    ref = _refine_matches_reference(D11, D21, idx, radius=radius, dilation_max=dilation_max, chunk=chunk)
    assert torch.equal(ours, ref)


def test_refinement_equals_reference_smooth_descriptors_float64():
    """Smooth descriptors make near-ties; in float64 the two summation orders still agree exactly."""
    W, H = 80, 60
    X11, X21, D11, D21 = _two_views(W, H, torch.float64)
    r = match(X11, X21, None, None, config=MatchingConfig(radius=0))
    ours = refine_matches(D11, D21, r.idx_proj)
    ref = _refine_matches_reference(D11, D21, r.idx_proj)
    assert torch.equal(ours, ref)


def test_refinement_half_inputs_equal_reference():
    g = torch.Generator().manual_seed(6)
    D11 = torch.nn.functional.normalize(torch.randn(1, 12, 14, 16, generator=g), dim=-1).half()
    D21 = torch.nn.functional.normalize(torch.randn(1, 12 * 14, 16, generator=g), dim=-1).half()
    idx = torch.randint(0, 12 * 14, (1, 12 * 14), generator=g)
    assert torch.equal(refine_matches(D11, D21, idx), _refine_matches_reference(D11, D21, idx))


def test_match_fast_equals_reference_pipeline():
    W, H = 96, 72
    X11, X21, D11, D21 = _two_views(W, H)
    r = match(X11, X21, D11, D21.reshape(1, H, W, -1))
    rays9 = ray_image(X11)
    tg, _ = safe_normalize(X21.reshape(1, -1, 3))
    n = torch.arange(H * W)[None]
    uv, _ = _projective_match_reference(rays9, tg, torch.stack([n % W, n // W], -1).float())
    idx_proj = uv[..., 0].long() + W * uv[..., 1].long()
    assert torch.equal(r.idx_proj, idx_proj)
    ref = _refine_matches_reference(D11, D21, idx_proj)
    # float32 near ties (two candidates' scores closer than the dot product's round-off, found on a float64 run)
    # may resolve differently; every other lane is the reference's, and the float64 answer
    ref64, tie = refinement_ties(D11, D21, idx_proj)
    assert 0 < tie.sum() < 0.01 * tie.numel(), tie.sum()  # smooth descriptors make a few, not many
    assert torch.equal(r.idx[~tie], ref[~tie]) and torch.equal(r.idx[~tie], ref64[~tie])
