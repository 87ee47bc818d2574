"""The ast-based parser of the official args string: accepts literals only, never evaluates code."""

from __future__ import annotations

import math

import pytest

from model.errors import CheckpointError
from model.official_args import config_from_official, parse_model_string

OFFICIAL = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
            "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
            "conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, "
            "dec_depth=12, dec_num_heads=12, two_confs=True, desc_conf_mode=('exp', 0, inf))")


def test_parse_official_string():
    kw = parse_model_string(OFFICIAL)
    assert kw["depth_mode"] == ("exp", -math.inf, math.inf)
    assert kw["img_size"] == (512, 512) and kw["two_confs"] is True
    cfg = config_from_official(kw)
    assert cfg.rope_base == 100.0 and cfg.desc_dim == 24 and cfg.desc_conf_mode == ("exp", 0, math.inf)
    assert cfg.hooks == (0, 6, 9, 12)


def test_landscape_only_and_defaults():
    kw = parse_model_string(OFFICIAL[:-1] + ", landscape_only=False)")
    cfg = config_from_official(kw)
    assert cfg.enc_depth == 24
    no_desc_conf = config_from_official(parse_model_string(OFFICIAL.replace(", desc_conf_mode=('exp', 0, inf)", "")))
    assert no_desc_conf.desc_conf_mode == no_desc_conf.conf_mode  # falls back to conf_mode, like the official code


@pytest.mark.parametrize("text, match", [
    ("__import__('os').system('echo pwned')", "single call like AsymmetricMASt3R"),
    ("AsymmetricMASt3R(enc_depth=__import__('os').getpid())", "not a plain literal"),
    ("AsymmetricMASt3R(enc_depth=2*12)", "not a plain literal"),
    ("AsymmetricMASt3R(24)", "keyword arguments"),
    ("AsymmetricMASt3R(**opts)", "keyword arguments"),
    ("AsymmetricMASt3R(enc_depth=24", "not a valid constructor call"),
    ("AsymmetricCroCo3DStereo(enc_depth=24)", "only AsymmetricMASt3R"),
    ("AsymmetricMASt3R(pos_embed='RoPE100'); x = 1", "not a valid constructor call"),
])
def test_rejects_code(text, match):
    with pytest.raises(CheckpointError, match=match):
        parse_model_string(text)


@pytest.mark.parametrize("change, match", [
    (("pos_embed='RoPE100'", "pos_embed='cosine'"), "only RoPE"),
    (("head_type='catmlp+dpt'", "head_type='dpt'"), "only 'catmlp\\+dpt'"),
    (("output_mode='pts3d+desc24'", "output_mode='pts3d'"), "pts3d\\+desc<N>"),
    (("patch_embed_cls='ManyAR_PatchEmbed'", "patch_embed_cls='os.system'"), "patch_embed_cls"),
    (("two_confs=True", "two_confs=True, wibble=3"), "unknown options \\['wibble'\\]"),
    (("enc_num_heads=16", "enc_num_heads=7"), "unsupported network"),
])
def test_rejects_unsupported(change, match):
    with pytest.raises(CheckpointError, match=match):
        config_from_official(parse_model_string(OFFICIAL.replace(*change)))


def test_missing_pos_embed_means_cosine():
    with pytest.raises(CheckpointError, match="only RoPE"):
        config_from_official(parse_model_string(OFFICIAL.replace("pos_embed='RoPE100', ", "")))
