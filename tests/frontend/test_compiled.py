"""The torch.compile-fused matching kernels (frontend.compiled) against the eager ones.

Dynamo's cheap ``eager`` backend traces the same graphs that ``inductor`` compiles, so most tests use it; one test
compiles the refinement with ``inductor`` for real when a C++ compiler is available.
"""

from __future__ import annotations

import shutil
import warnings

import pytest
import torch

import frontend.compiled as fc
from frontend.config import MatchingConfig
from frontend.errors import FrontendConfigError
from frontend.matching import _refine_matches_reference, match, projective_match, ray_image, refine_matches
from geometry.rays import safe_normalize
from tests.frontend.test_matching_fast import _two_views


def _random_desc(B: int, H: int, W: int, F: int = 8, seed: int = 4):
    g = torch.Generator().manual_seed(seed)
    D11 = torch.nn.functional.normalize(torch.randn(B, H, W, F, generator=g), dim=-1)
    D21 = torch.nn.functional.normalize(torch.randn(B, H * W, F, generator=g), dim=-1)
    idx = torch.randint(0, H * W, (B, H * W), generator=g)
    return D11, D21, idx


@pytest.mark.parametrize(("radius", "dilation_max", "chunk"), [(3, 5, 1000), (1, 2, 7)])
def test_compiled_refinement_equals_eager(radius, dilation_max, chunk):
    D11, D21, idx = _random_desc(2, 9, 10)
    ref = refine_matches(D11, D21, idx, radius=radius, dilation_max=dilation_max, chunk=chunk)
    out = refine_matches(D11, D21, idx, radius=radius, dilation_max=dilation_max, chunk=chunk,
                         compile_backend="eager")
    assert out.dtype == idx.dtype and torch.equal(out, ref)


def test_compiled_refinement_on_smooth_descriptors_equals_reference():
    W, H = 40, 30  # the shapes of the other tests here: no recompilation
    X11, X21, D11, D21 = _two_views(W, H)
    idx = match(X11, X21, None, None, config=MatchingConfig(radius=0)).idx_proj
    ref = _refine_matches_reference(D11, D21, idx)
    assert torch.equal(refine_matches(D11, D21, idx, compile_backend="eager"), ref)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_table_is_the_float32_search_on_rounded_descriptors(dtype):
    """``table_dtype`` only rounds the stored descriptors: the result is the float32 search on rounded inputs."""
    D11, D21, idx = _random_desc(1, 11, 13, F=24, seed=7)
    rounded = refine_matches(D11.to(dtype).float(), D21.to(dtype).float(), idx)
    assert torch.equal(refine_matches(D11, D21, idx, table_dtype=dtype), rounded)
    assert torch.equal(refine_matches(D11, D21, idx, table_dtype=dtype, compile_backend="eager"), rounded)


def test_refine_precision_config_reaches_the_kernel():
    X11, X21, D11, D21 = _two_views(24, 18)
    D21 = D21.reshape(1, 18, 24, -1)
    full = match(X11, X21, D11, D21)
    half = match(X11, X21, D11, D21, config=MatchingConfig(refine_precision="float16"))
    exp = refine_matches(D11.half().float(), D21.reshape(1, 18 * 24, -1).half().float(), full.idx_proj)
    assert torch.equal(half.idx, exp) and torch.equal(half.valid, full.valid)
    with pytest.raises(FrontendConfigError, match="refine_precision"):
        MatchingConfig(refine_precision="float8")  # type: ignore[arg-type]


def test_compiled_projective_match_equals_eager():
    """Traced with dynamo's ``eager`` backend the fused step does the eager kernel's float32 arithmetic exactly
    (``inductor`` may contract multiply-adds: agreement to round-off, counted by ``bench/frontend.py``)."""
    W, H = 40, 30
    X11, X21, _, _ = _two_views(W, H)
    rays9 = ray_image(torch.cat([X11, X11.flip(2)]))  # a batch of two images (compiled one image at a time)
    tg, _ = safe_normalize(torch.cat([X21, X21]).reshape(2, -1, 3))
    g = torch.Generator().manual_seed(2)
    uv0 = (torch.rand(2, H * W, 2, generator=g) * torch.tensor([W + 4.0, H + 4.0]) - 2)
    for it in (1, 10):
        uv_a, conv_a = projective_match(rays9, tg, uv0, max_iter=it)
        uv_b, conv_b = projective_match(rays9, tg, uv0, max_iter=it, compile_backend="eager")
        assert torch.equal(uv_a, uv_b) and torch.equal(conv_a, conv_b)  # same float32 arithmetic, bit for bit


def test_match_with_both_compiled_kernels_equals_eager():
    X11, X21, D11, D21 = _two_views(40, 30)  # the shapes of the other tests here: no recompilation
    X, Y, Da, Db = X11, X21, D11, D21.reshape(1, 30, 40, -1)
    ref = match(X, Y, Da, Db)
    out = match(X, Y, Da, Db, config=MatchingConfig(refine_compile="eager", match_compile="eager"))
    for a, b in ((ref.idx, out.idx), (ref.valid, out.valid), (ref.idx_proj, out.idx_proj)):
        assert torch.equal(a, b)


def test_failed_compilation_warns_once_and_falls_back_to_eager(monkeypatch):
    monkeypatch.setattr(fc, "_CACHE", {})
    D11, D21, idx = _random_desc(1, 7, 8)
    ref = refine_matches(D11, D21, idx)
    with pytest.warns(RuntimeWarning, match="no_such_backend"):
        out = refine_matches(D11, D21, idx, compile_backend="no_such_backend")
    assert torch.equal(out, ref)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the second call does not try (or warn) again
        assert torch.equal(refine_matches(D11, D21, idx, compile_backend="no_such_backend"), ref)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("c++") is None, reason="inductor needs a C++ compiler")
def test_inductor_refinement_equals_eager():
    """The real fused kernel (compiled once; the on-disk inductor cache makes later runs fast)."""
    D11, D21, idx = _random_desc(2, 12, 16, F=24, seed=11)
    ref = refine_matches(D11, D21, idx)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would hide a broken kernel
        out = refine_matches(D11, D21, idx, compile_backend="inductor")
    assert torch.equal(out, ref)
