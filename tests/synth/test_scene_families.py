"""Scenes: determinism per seed, families that differ, objects clear of the walkway."""

from __future__ import annotations

import colorsys
from functools import cache

import numpy as np
import pytest

from synth import FAMILIES, HELD_OUT_FAMILIES, TRAIN_FAMILIES, get_family
from synth import build_scene as _build
from synth.textures import TEXTURE_KINDS, make_texture


@cache
def build_scene(*, seed, family):
    return _build(seed=seed, family=family)


def test_deterministic_per_seed_and_family():
    a = _build(seed=1, family="office")
    b = build_scene(seed=1, family="office")
    np.testing.assert_array_equal(a.textures, b.textures)
    np.testing.assert_array_equal(a.box_centre, b.box_centre)
    np.testing.assert_array_equal(a.light_pos, b.light_pos)
    c = build_scene(seed=2, family="office")
    assert a.room.tolist() != c.room.tolist()
    d = build_scene(seed=1, family="apartment")
    assert a.room.tolist() != d.room.tolist()


def test_family_split():
    assert len(TRAIN_FAMILIES) >= 3 and 1 <= len(HELD_OUT_FAMILIES) <= 2
    assert set(TRAIN_FAMILIES) | set(HELD_OUT_FAMILIES) == set(FAMILIES)
    with pytest.raises(ValueError, match="unknown scene family"):
        get_family("castle")
    # the held-out neon palette uses hues that no training family can draw
    neon = get_family("neon").palette.hues
    for name in TRAIN_FAMILIES:
        for lo, hi in get_family(name).palette.hues:
            for nlo, nhi in neon:
                assert hi <= nlo or lo >= nhi, (name, (lo, hi))


def _mean_hue_sat(scene):
    px = scene.textures.reshape(-1, 3)[::97]
    hsv = np.array([colorsys.rgb_to_hsv(*p) for p in px])
    return hsv[:, 0], hsv[:, 1]


def test_families_look_different():
    neon_h, neon_s = _mean_hue_sat(build_scene(seed=1, family="neon"))
    app_h, app_s = _mean_hue_sat(build_scene(seed=1, family="apartment"))
    low = build_scene(seed=1, family="lowtex")
    assert np.mean((neon_h > 0.7) & (neon_h < 0.97)) > 0.8
    assert np.mean((app_h > 0.7) & (app_h < 0.97)) < 0.05
    assert neon_s.mean() > app_s.mean()
    # low-texture family: much less texture contrast than a training family
    off = build_scene(seed=1, family="office")
    assert low.textures.std(axis=(1, 2)).mean() < 0.5 * off.textures.std(axis=(1, 2)).mean()
    # geometry style: neon has thinner objects than workshop
    assert (build_scene(seed=2, family="neon").box_half[:, :2].mean()
            < build_scene(seed=2, family="workshop").box_half[:, :2].mean())


@pytest.mark.parametrize("family", list(FAMILIES))
def test_objects_clear_of_walkway_and_inside_room(family):
    for seed in (1, 2):
        s = build_scene(seed=seed, family=family)
        assert s.n_boxes >= 1
        walk = s.walkway.points(200)
        pts = np.concatenate([walk, np.full((200, 1), s.walkway.height)], 1)
        assert not s.inside_object(pts, margin=0.3).any()
        R = s.box_rotation()
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        corners = s.box_centre[:, None] + np.einsum("nij,nkj->nki", R, signs[None] * s.box_half[:, None])
        assert np.all(corners >= -1e-9) and np.all(corners <= s.room + 1e-9)
        assert np.all(s.box_centre[:, 2] - s.box_half[:, 2] >= -1e-9)
        assert np.all(s.box_centre[:, 2] + s.box_half[:, 2] <= s.room[2] + 1e-9)


def test_textures_tile_and_bad_kind():
    rng = np.random.default_rng(0)
    pal = get_family("apartment").palette
    for kind in TEXTURE_KINDS:
        t = make_texture(rng, kind=kind, palette=pal, size=32)
        assert t.shape == (32, 32, 3) and t.dtype == np.float32 and t.min() >= 0 and t.max() <= 1
        # seamless: the jump across the border is like a jump between two inner columns (a checker's border
        # is one of its cell edges, so compare with the largest inner jump, not the mean)
        inner = np.abs(np.diff(t, axis=1)).mean(axis=(0, 2))
        border = np.abs(t[:, 0] - t[:, -1]).mean()
        assert border < 1.5 * inner.max() + 1e-3, kind
    with pytest.raises(ValueError, match="unknown texture kind"):
        make_texture(rng, kind="marble", palette=pal)


def test_tables_are_tops_on_legs_sharing_textures():
    s = build_scene(seed=2, family="office")
    tops = np.nonzero(np.isclose(s.box_half[:, 2], 0.02))[0]
    assert len(tops) >= 1
    k = int(tops[0])
    legs = list(range(k + 1, k + 5))
    assert np.all(s.box_half[legs, 0] < 0.03)  # thin legs
    np.testing.assert_allclose(s.box_centre[legs, 2] - s.box_half[legs, 2], 0.0, atol=1e-9)  # on the floor
    top_bottom = s.box_centre[k, 2] - s.box_half[k, 2]
    np.testing.assert_allclose(s.box_centre[legs, 2] + s.box_half[legs, 2], top_bottom, atol=1e-9)  # carry the top
    assert len(set(s.box_texture[[k, *legs]].tolist())) == 1
    assert s.textures.shape[0] == 6 + 2 * len(set(s.box_texture.tolist()))
