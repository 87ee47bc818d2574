"""Pointmap fusion modes (confidence-weighted average by default)."""

from __future__ import annotations

import pytest
import torch

from frontend.errors import FrontendError
from frontend.fusion import MapState, from_spherical, fuse, init_map, to_spherical

N = 50


def _maps(k: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(N, 3, generator=g) + torch.tensor([0, 0, 3.0]) for _ in range(k)]


def test_equal_confidence_maps_fuse_to_their_mean():
    maps = _maps(5)
    state = None
    for X in maps:
        state = fuse(state, X, torch.full((N,), 2.0))
    torch.testing.assert_close(state.X, torch.stack(maps).mean(0), atol=1e-5, rtol=0)
    assert state.N == 5 and state.N_updates == 5
    torch.testing.assert_close(state.average_conf(), torch.full((N,), 2.0))


def test_weighted_average_uses_confidences():
    a, b = _maps(2)
    s = fuse(init_map(a, torch.full((N,), 1.0)), b, torch.full((N,), 3.0))
    torch.testing.assert_close(s.X, 0.25 * a + 0.75 * b)
    torch.testing.assert_close(s.C, torch.full((N,), 4.0))


def test_first_recent_best_score_indep_conf():
    a, b, c = _maps(3)
    ca, cb, cc = torch.full((N,), 2.0), torch.full((N,), 5.0), torch.full((N,), 1.0)
    s = fuse(fuse(init_map(a, ca), b, cb, mode="first"), c, cc, mode="first")
    assert torch.equal(s.X, b) and s.N == 1 and s.N_updates == 3  # only the first update replaces
    s = fuse(fuse(init_map(a, ca), b, cb, mode="recent"), c, cc, mode="recent")
    assert torch.equal(s.X, c) and s.N == 1
    s = fuse(fuse(init_map(a, ca), b, cb, mode="best_score"), c, cc, mode="best_score")
    assert torch.equal(s.X, b) and s.score == 5.0  # c scores lower than b
    cmix = torch.where(torch.arange(N) % 2 == 0, torch.full((N,), 3.0), torch.full((N,), 1.0))
    s = fuse(init_map(a, ca), b, cmix, mode="indep_conf")
    even = torch.arange(N) % 2 == 0
    assert torch.equal(s.X[even], b[even]) and torch.equal(s.X[~even], a[~even])
    assert torch.equal(s.C, torch.maximum(ca, cmix))


def test_spherical_roundtrip_and_equal_direction_average():
    a = _maps(1)[0]
    torch.testing.assert_close(from_spherical(to_spherical(a)), a, atol=1e-5, rtol=0)
    s = fuse(init_map(a, torch.ones(N)), 3 * a, torch.ones(N), mode="weighted_spherical")
    torch.testing.assert_close(s.X, 2 * a, atol=1e-4, rtol=1e-4)


def test_uninitialised_state_takes_new_map():
    a = _maps(1)[0]
    empty = MapState(X=torch.zeros(N, 3), C=torch.zeros(N), N=0, N_updates=0)
    assert torch.isinf(empty.average_conf()).all()
    s = fuse(empty, a, torch.full((N,), 2.0))
    assert torch.equal(s.X, a) and s.N == 1


def test_bad_input_raises():
    a = _maps(1)[0]
    with pytest.raises(FrontendError, match="mode"):
        fuse(init_map(a, torch.ones(N)), a, torch.ones(N), mode="median")
    with pytest.raises(FrontendError, match="does not match"):
        fuse(init_map(a, torch.ones(N)), a[:10], torch.ones(10))
    with pytest.raises(FrontendError, match="expected X"):
        init_map(a, torch.ones(N, 1))
