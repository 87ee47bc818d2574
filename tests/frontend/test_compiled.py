"""The torch.compile-fused matching kernels (frontend.compiled) against the eager ones.

Dynamo's cheap ``eager`` backend traces the same graphs that ``inductor`` compiles, so most tests use it (bit for
bit equal to the eager kernels); three tests compile with ``inductor`` for real (one shape per kernel, plus the padded
refinement's), which may differ from eager only on the near-tie lanes. They need a C++ compiler: skipped without one,
except under CI, where that is a failure.
"""

from __future__ import annotations

import os
import warnings

import pytest
import torch

import frontend.compiled as fc
from frontend.config import MatchingConfig
from frontend.errors import FrontendConfigError
from frontend.matching import _refine_matches_reference, match, projective_match, ray_image, refine_matches
from geometry.rays import safe_normalize
from tests.frontend.near_ties import refinement_ties, rounding_sensitive
from tests.frontend.test_matching_fast import TOL_PX, _near_pixel_edge, _two_views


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


def _need_compiler() -> None:
    """Skip without a C++ compiler, except under CI (``CI`` set), which installs g++: there it is a failure."""
    if not fc.compiler_available():
        if os.environ.get("CI"):
            pytest.fail("no C++ compiler on PATH: inductor's kernels cannot be tested (CI installs g++)")
        pytest.skip("inductor needs a C++ compiler")


def test_inductor_refinement_equals_eager_except_at_near_ties():
    """The real fused refinement kernel (inductor sums the dot products in its own order) on smooth descriptors,
    which make near ties: the matches equal the eager kernel's on every lane whose two best candidate scores are
    further apart than float32 round-off (tests/frontend/near_ties.py), and the float64 answer there."""
    _need_compiler()
    W, H = 40, 30  # the shapes of the other tests here: one compilation
    X11, X21, D11, D21 = _two_views(W, H)
    idx = match(X11, X21, None, None, config=MatchingConfig(radius=0)).idx_proj
    ref = refine_matches(D11, D21, idx)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would hide a broken kernel
        out = refine_matches(D11, D21, idx, compile_backend="inductor")
    assert not fc.failed(fc.refine_levels, "inductor")
    ref64, tie = refinement_ties(D11, D21, idx)
    assert tie.sum() < 0.01 * tie.numel()
    assert torch.equal(out[~tie], ref[~tie]) and torch.equal(out[~tie], ref64[~tie])
    assert not torch.equal(out, idx)  # the refinement moved matches: the comparison is not of two no-ops


def test_inductor_projective_match_equals_eager_to_round_off():
    """The real fused LM iteration (inductor may contract multiply-adds) against the eager kernel: every lane whose
    answer does not depend on float32 rounding (tests/frontend/near_ties.py) agrees to TOL_PX pixels with the same
    converged flag and integer pixel."""
    _need_compiler()
    W, H = 40, 30
    X11, X21, _, _ = _two_views(W, H)
    rays9 = ray_image(X11)
    tg, _ = safe_normalize(X21.reshape(1, -1, 3))
    g = torch.Generator().manual_seed(2)
    uv0 = (torch.rand(1, H * W, 2, generator=g) * torch.tensor([W + 4.0, H + 4.0]) - 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        uv_a, conv_a = projective_match(rays9, tg, uv0, compile_backend="inductor")
    assert not fc.failed(fc.projective_step, "inductor")
    _, _, tie = rounding_sensitive(lambda r, t, u: projective_match(r, t, u), rays9, tg, uv0, tol_px=TOL_PX)
    uv_b, conv_b = projective_match(rays9, tg, uv0)
    tie = tie | _near_pixel_edge(uv_b)
    assert tie.float().mean() < 0.02, tie.float().mean()
    far = (uv_a - uv_b).abs().amax(-1)
    assert (far[~tie] <= TOL_PX).all(), far[~tie].max()
    assert torch.equal(conv_a[~tie], conv_b[~tie]) and torch.equal(uv_a.long()[~tie], uv_b.long()[~tie])
    assert conv_b.float().mean() > 0.5  # most lanes converge: the comparison covers real matches


def test_padded_width_rounds_float32_up_to_avx512_vectors(monkeypatch):
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    assert [fc.padded_width(n, torch.float32, "cpu") for n in (24, 16, 1, 33)] == [32, 16, 16, 48]
    assert fc.padded_width(24, torch.float16, "cpu") == 24  # half-precision tables are left as they are
    assert fc.padded_width(24, torch.float64, "cpu") == 24
    assert fc.padded_width(24, torch.float32, "cuda:0") == 24
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")  # 8-wide: 24 is whole vectors
    assert fc.padded_width(24, torch.float32, "cpu") == 24


def test_inductor_refinement_on_padded_descriptors_is_the_unpadded_one(monkeypatch):
    """Zero channels added for whole vectors (24 -> 32) leave every score's float sum, so every match, unchanged."""
    import frontend.matching as fm

    _need_compiler()
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    D11, D21, idx = _random_desc(1, 24, 32, F=24, seed=5)
    idx = (idx[:, :1] * 0 + torch.arange(24 * 32)).clone()  # start at the same pixel: many close candidates
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        padded = refine_matches(D11, D21, idx, compile_backend="inductor")
        monkeypatch.setattr(fm, "padded_width", lambda n, dtype, device: n)
        plain = refine_matches(D11, D21, idx, compile_backend="inductor")
    assert torch.equal(padded, plain) and not torch.equal(padded, idx)


def test_auto_is_inductor_on_a_cpu_with_a_compiler(monkeypatch):
    monkeypatch.delenv(fc.KERNELS_ENV, raising=False)
    monkeypatch.setattr(fc, "compiler_available", lambda: True)
    assert fc.resolve_backend("auto", "cpu") == "inductor"
    assert fc.resolve_backend("auto", torch.device("cpu")) == "inductor"
    assert fc.resolve_backend("auto", "cuda:0") is None  # the kernels are CPU-tuned: eager on a GPU
    for name in (None, "eager", "inductor"):  # anything else is taken as it is
        assert fc.resolve_backend(name, "cpu") == name
    monkeypatch.setattr(fc, "compiler_available", lambda: False)
    assert fc.resolve_backend("auto", "cpu") is None  # no compiler: the eager kernel, no warning
    monkeypatch.setattr(fc, "compiler_available", lambda: True)
    monkeypatch.setenv(fc.KERNELS_ENV, "Eager")
    assert fc.resolve_backend("auto", "cpu") is None  # ONLINE3R_KERNELS=eager: no compilation
    assert fc.resolve_backend("inductor", "cpu") == "inductor"  # ... unless a backend is named


def test_compiler_available_looks_on_path(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CXX", raising=False)
    assert not fc.compiler_available()
    cxx = tmp_path / "g++"
    cxx.write_text("#!/bin/sh\n")
    cxx.chmod(0o755)
    assert fc.compiler_available()


def test_auto_without_a_compiler_matches_as_eager(monkeypatch):
    monkeypatch.delenv(fc.KERNELS_ENV, raising=False)
    monkeypatch.setattr(fc, "compiler_available", lambda: False)
    X11, X21, D11, D21 = _two_views(40, 30)
    D21 = D21.reshape(1, 30, 40, -1)
    ref = match(X11, X21, D11, D21, config=MatchingConfig(refine_compile=None, match_compile=None))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no compile attempt, no fallback warning
        out = match(X11, X21, D11, D21, config=MatchingConfig())
    assert torch.equal(out.idx, ref.idx) and torch.equal(out.valid, ref.valid)


def test_batched_refinement_reuses_the_one_image_kernel(monkeypatch):
    """The compiled refinement runs image by image on per-image tables: a batch of three images calls the kernel
    with the shapes of a single image (no recompilation per batch size) and equals the eager result."""
    shapes = []
    real = fc.run_compiled

    def spy(fn, backend, *args, **kwargs):
        shapes.append(tuple(tuple(a.shape) for a in args if isinstance(a, torch.Tensor)))
        return real(fn, backend, *args, **kwargs)

    monkeypatch.setattr("frontend.matching.run_compiled", spy)
    D11, D21, idx = _random_desc(3, 9, 10)
    ref = refine_matches(D11, D21, idx)
    out = refine_matches(D11, D21, idx, compile_backend="eager")
    assert torch.equal(out, ref)
    one = refine_matches(D11[:1], D21[:1], idx[:1], compile_backend="eager")
    assert torch.equal(one, ref[:1])
    assert len(set(shapes)) == 1 and len(shapes) == 4  # 3 images + 1, each one chunk of the same shapes


def test_warm_up_reports_the_kernels_and_compiles_nothing_when_eager(monkeypatch):
    from frontend.matching import warm_up

    calls = []
    monkeypatch.setattr("frontend.matching.run_compiled", lambda fn, *a, **k: calls.append(fn.__name__))
    eager = warm_up(MatchingConfig(refine_compile=None, match_compile=None), height=12, width=16, desc_dim=8)
    assert eager == {"refine": None, "match": None, "seconds": 0.0} and not calls
    monkeypatch.setattr(fc, "compiler_available", lambda: True)
    monkeypatch.delenv(fc.KERNELS_ENV, raising=False)
    r = warm_up(MatchingConfig(), height=12, width=16, desc_dim=8)  # the spy returns None: eager fallback
    assert (r["refine"], r["match"]) == ("inductor", "inductor") and r["seconds"] > 0
    assert set(calls) == {"refine_levels", "projective_step"}
    calls.clear()
    r = warm_up(MatchingConfig(), height=12, width=16, desc_dim=None)  # no descriptors: no refinement
    assert r["refine"] is None and set(calls) == {"projective_step"}


def test_warm_up_reports_a_failed_compilation_as_eager(monkeypatch):
    from frontend.matching import warm_up

    monkeypatch.setattr(fc, "_CACHE", {})
    with pytest.warns(RuntimeWarning, match="no_such_backend"):
        r = warm_up(MatchingConfig(refine_compile="no_such_backend", match_compile=None), height=12, width=16,
                    desc_dim=8)
    assert r["refine"] is None and r["match"] is None
