"""Dense matching: projective matching, distance test, descriptor refinement, match quality."""

from __future__ import annotations

import pytest
import torch

from frontend.config import MatchingConfig
from frontend.errors import FrontendError
from frontend.matching import match, match_quality, projective_match, ray_image, refine_matches
from frontend.synthetic import camera_points, default_intrinsics, fourier_descriptors
from geometry import sim3

W, H = 64, 48


def _scene(W: int = W, H: int = H):
    K = default_intrinsics(W, H)
    T1 = sim3.identity(dtype=torch.float64)
    X1 = camera_points(K, T1)
    return K, T1, X1


def test_exact_correspondences_recovered():
    """View-2 points are view-1 points at a known warp: >= 99% of matches must be exactly that pixel."""
    K, T1, X1 = _scene()
    u = torch.arange(W).repeat(H)
    v = torch.arange(H).repeat_interleave(W)
    # Smooth non-rigid warp: shift by (+3, -2) plus a slow ripple, clamped inside the image.
    gu = (u + 3 + (2 * torch.sin(v / 7.0)).round().long()).clamp(0, W - 1)
    gv = (v - 2 + (torch.cos(u / 9.0)).round().long()).clamp(0, H - 1)
    gt = gu + W * gv
    X21 = X1[gt]
    D1 = fourier_descriptors(X1, wavelength=2.0).float()
    D21 = D1[gt]
    r = match(X1.float().reshape(1, H, W, 3), X21.float().reshape(1, H, W, 3), D1.reshape(1, H, W, -1),
              D21.reshape(1, H, W, -1))
    exact = (r.idx[0] == gt).float().mean().item()
    assert exact >= 0.99, exact
    # Targets on the outermost row / column are out of the projective matcher's clamp box [1, W-2] x [1, H-2].
    interior = (gu > 0) & (gu < W - 1) & (gv > 0) & (gv < H - 1)
    assert r.valid[0][interior].float().mean().item() >= 0.99
    # The projective match alone is within one pixel (truncation); refinement makes it exact.
    du = (r.idx_proj[0] % W - gu).abs()
    dv = (r.idx_proj[0] // W - gv).abs()
    assert ((du <= 1) & (dv <= 1)).float().mean().item() >= 0.97


def test_two_view_render_matches_within_one_pixel_and_flags_outside():
    K, T1, X1 = _scene()
    T2 = sim3.exp(torch.tensor([0.08, -0.03, 0.02, 0.02, 0.03, -0.01, 0.0], dtype=torch.float64))
    X2 = camera_points(K, T2)
    X21 = sim3.act(sim3.relative(T1, T2), X2)
    Xw1, Xw2 = sim3.act(T1, X1), sim3.act(T2, X2)
    D1, D2 = fourier_descriptors(Xw1, wavelength=2.0).float(), fourier_descriptors(Xw2, wavelength=2.0).float()
    r = match(X1.float().reshape(1, H, W, 3), X21.float().reshape(1, H, W, 3), D1.reshape(1, H, W, -1),
              D2.reshape(1, H, W, -1))
    u = K.fx * X21[:, 0] / X21[:, 2] + K.cx
    v = K.fy * X21[:, 1] / X21[:, 2] + K.cy
    inside = (u > 1) & (u < W - 2) & (v > 1) & (v < H - 2)
    idx, valid = r.idx[0], r.valid[0]
    err = torch.stack([idx % W - u, idx // W - v], -1).abs().amax(-1)
    ok = inside & valid
    assert ok.float().sum() / inside.float().sum() >= 0.97
    assert (err[ok] <= 1.0).float().mean().item() >= 0.98
    # Far outside the image nothing may pass the 3-D distance test.
    far = (u < -3) | (u > W + 2) | (v < -3) | (v > H + 2)
    assert far.any()
    assert not valid[far].any()


def test_warm_start_at_solution_stays():
    K, T1, X1 = _scene()
    perm = torch.roll(torch.arange(H * W).reshape(H, W), shifts=(2, 3), dims=(0, 1)).reshape(-1)
    X21 = X1[perm]
    X1f, X21f = X1.float().reshape(1, H, W, 3), X21.float().reshape(1, H, W, 3)
    r = match(X1f, X21f, None, None, idx_init=perm[None])
    interior = (perm % W > 0) & (perm % W < W - 1) & (perm // W > 0) & (perm // W < H - 1)
    # Without descriptors the float solution is truncated, so it may land one pixel below/left of the exact one.
    du = r.idx[0][interior] % W - perm[interior] % W
    dv = r.idx[0][interior] // W - perm[interior] // W
    assert bool(((du <= 0) & (du >= -1) & (dv <= 0) & (dv >= -1)).all())
    D = fourier_descriptors(X1, wavelength=2.0).float()
    r = match(X1f, X21f, D.reshape(1, H, W, -1), D[perm].reshape(1, H, W, -1), idx_init=perm[None])
    assert (r.idx[0][interior] == perm[interior]).float().mean() >= 0.99


def _ref_refine(D11, D21, idx, radius, dilation_max):
    """Per-pixel Python reference of §5.4 (slow; small images only)."""
    _, Hh, Ww, _ = D11.shape
    out = idx.clone()
    for n in range(idx.shape[1]):
        cu, cv = int(idx[0, n]) % Ww, int(idx[0, n]) // Ww
        best = 6.103515625e-05
        bu, bv = cu, cv
        for d in range(dilation_max, 0, -1):
            ru = cu = bu
            rv = cv = bv
            for i in range(2 * radius + 1):
                for j in range(2 * radius + 1):
                    uu = ru - radius * d + i * d
                    vv = rv - radius * d + j * d
                    if not (0 <= uu < Ww and 0 <= vv < Hh):
                        continue
                    s = float(D11[0, vv, uu] @ D21[0, n])
                    if s > best:
                        best, bu, bv = s, uu, vv
        out[0, n] = bu + Ww * bv
    return out


@pytest.mark.parametrize("radius,dilation_max", [(3, 5), (2, 2), (1, 1)])
def test_refinement_matches_reference(radius, dilation_max):
    g = torch.Generator().manual_seed(1)
    Hh, Ww = 11, 13
    D11 = torch.nn.functional.normalize(torch.randn(1, Hh, Ww, 8, generator=g), dim=-1)
    D21 = torch.nn.functional.normalize(torch.randn(1, Hh * Ww, 8, generator=g), dim=-1)
    D21[0, :5] = -D11.reshape(-1, 8)[:5]  # some queries with no positive score anywhere nearby
    idx = torch.randint(0, Hh * Ww, (1, Hh * Ww), generator=g)
    ours = refine_matches(D11, D21, idx, radius=radius, dilation_max=dilation_max, chunk=17)
    ref = _ref_refine(D11, D21, idx, radius, dilation_max)
    assert torch.equal(ours, ref)


def test_refinement_zero_radius_is_identity():
    D = torch.randn(1, 4, 5, 3)
    idx = torch.arange(20)[None]
    assert torch.equal(refine_matches(D, D.reshape(1, 20, 3), idx, radius=0), idx)


def _ref_proj(rays9, target, uv, iters, lam0, thresh):
    """Scalar reference of one lane of §5.2 (bilinear sampling written out)."""
    _, Hh, Ww, _ = rays9.shape
    img = rays9[0].double()

    def sample(u, v):
        u0, v0 = int(u), int(v)
        a, b = u - u0, v - v0
        return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1] + (1 - a) * b * img[v0 + 1, u0]
                + a * b * img[v0 + 1, u0 + 1])

    def clamp(u, v):
        return min(max(u, 1.0), Ww - 2.0), min(max(v, 1.0), Hh - 2.0)

    u, v = clamp(float(uv[0]), float(uv[1]))
    lam = lam0
    conv = False
    t = target.double()
    for _ in range(iters):
        s = sample(u, v)
        r = s[:3] / s[:3].norm()
        gx, gy = s[3:6], s[6:9]
        e = r - t
        cost = float(e @ e)
        a00, a01, a11 = float(gx @ gx) + lam, float(gx @ gy), float(gy @ gy) + lam
        b0, b1 = -float(gx @ e), -float(gy @ e)
        det = a00 * a11 - a01 * a01
        du, dv = (a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det
        nu, nv = clamp(u + du, v + dv)
        s2 = sample(nu, nv)
        r2 = s2[:3] / s2[:3].norm()
        cost2 = float((r2 - t) @ (r2 - t))
        if cost2 < cost:
            u, v, lam, conv = nu, nv, lam * 0.1, cost2 < thresh
        else:
            lam, conv = lam * 10, cost < thresh
    return u, v, conv


def test_projective_match_matches_scalar_reference():
    K, T1, X1 = _scene()
    rays9 = ray_image(X1.reshape(1, H, W, 3))
    g = torch.Generator().manual_seed(3)
    tgt = torch.nn.functional.normalize(X1[torch.randint(0, H * W, (20,), generator=g)]
                                        + 0.01 * torch.randn(20, 3, generator=g, dtype=torch.float64), dim=-1)
    uv0 = torch.rand(20, 2, generator=g, dtype=torch.float64) * torch.tensor([W - 1.0, H - 1.0], dtype=torch.float64)
    uv, conv = projective_match(rays9, tgt[None], uv0[None])
    for k in range(20):
        ru, rv, rc = _ref_proj(rays9, tgt[k], uv0[k], 10, 1e-8, 1e-6)
        assert abs(float(uv[0, k, 0]) - ru) < 1e-6 and abs(float(uv[0, k, 1]) - rv) < 1e-6
        assert bool(conv[0, k]) == rc


def test_ray_image_gradients_are_scharr_of_rays():
    X = torch.randn(1, 6, 7, 3, dtype=torch.float64) + torch.tensor([0, 0, 3.0], dtype=torch.float64)
    img = ray_image(X)
    rays = X / X.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(img[..., :3], rays)
    # interior pixel (2, 3): gx = sum_k w_k * (r[v+dv, u+1] - r[v+dv, u-1])
    v, u = 2, 3
    gx = (3 * (rays[0, v - 1, u + 1] - rays[0, v - 1, u - 1]) + 10 * (rays[0, v, u + 1] - rays[0, v, u - 1])
          + 3 * (rays[0, v + 1, u + 1] - rays[0, v + 1, u - 1])) / 32
    gy = (3 * (rays[0, v + 1, u - 1] - rays[0, v - 1, u - 1]) + 10 * (rays[0, v + 1, u] - rays[0, v - 1, u])
          + 3 * (rays[0, v + 1, u + 1] - rays[0, v - 1, u + 1])) / 32
    torch.testing.assert_close(img[0, v, u, 3:6], gx)
    torch.testing.assert_close(img[0, v, u, 6:9], gy)


def test_match_quality_is_geometric_mean():
    Q11 = torch.tensor([[1.0, 4.0, 9.0]])
    Q21 = torch.tensor([[4.0, 1.0, 1.0]])
    idx = torch.tensor([[2, 0, 1]])
    torch.testing.assert_close(match_quality(Q11, Q21, idx), torch.tensor([[6.0, 1.0, 2.0]]))


def test_zero_points_do_not_produce_nan():
    X = torch.zeros(1, 8, 9, 3)
    X[0, 4:, :, 2] = 2.0
    r = match(X, X.clone(), None, None)
    assert r.idx.min() >= 0 and r.idx.max() < 72
    assert not r.valid[0, :36].any()  # zero points have no ray
    assert r.valid[0, 36:].float().mean() > 0.5


def test_bad_shapes_raise():
    with pytest.raises(FrontendError, match="X11"):
        match(torch.zeros(8, 9, 3), torch.zeros(8, 9, 3), None, None)
    with pytest.raises(FrontendError, match="idx_init"):
        match(torch.ones(1, 8, 9, 3), torch.ones(1, 8, 9, 3), None, None, idx_init=torch.zeros(1, 5, dtype=torch.long))
    with pytest.raises(FrontendError, match="matching.max_iter"):
        MatchingConfig(max_iter=0)
