"""Config validation, presets and JSON round trip."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

import model
from model.config import MASt3RConfig


def test_official_defaults():
    cfg = model.get_preset("official")
    assert cfg == MASt3RConfig()
    assert (cfg.dpt_layer_dims, cfg.dpt_feature_dim, cfg.dpt_last_dim, cfg.local_mlp_ratio) == \
        ((96, 192, 384, 768), 256, 128, 4.0)
    assert cfg.hooks == (0, 6, 9, 12) and cfg.enc_head_dim == 64 and cfg.prompt_mode == "vpt"


def test_fixture_preset_hooks():
    assert model.get_preset("fixture-tiny").hooks == (0, 5, 7, 10)


@pytest.mark.parametrize("name", sorted(model.PRESETS))
def test_json_roundtrip(name):
    cfg = model.get_preset(name)
    text = json.dumps(cfg.to_dict())
    assert MASt3RConfig.from_dict(json.loads(text)) == cfg


@pytest.mark.parametrize("name", ["test-small", "mid", "official"])
def test_presets_build_on_meta(name):
    with torch.device("meta"):
        net = model.MASt3R(model.get_preset(name))
    assert net.config == model.get_preset(name)


@pytest.mark.parametrize("change, match", [
    ({"enc_num_heads": 5}, "divisible by 4"),
    ({"enc_embed_dim": 0}, "positive integer"),
    ({"patch_size": 8}, "patch_size 16"),
    ({"dpt_hooks": (1, 2, 3, 4)}, "dpt_hooks"),
    ({"dpt_hooks": (0, 2, 3, 13)}, "dpt_hooks"),
    ({"depth_mode": ("exp", 0.0, 1.0)}, "depth_mode"),
    ({"prompt_mode": "shallow"}, "prompt_mode"),
    ({"desc_mode": "l2"}, "desc_mode"),
    ({"head_type": "linear"}, "head_type"),
])
def test_invalid(change, match):
    with pytest.raises(model.ConfigError, match=match):
        dataclasses.replace(MASt3RConfig(), **change)


def test_unknown_preset_and_keys():
    with pytest.raises(model.ConfigError, match="unknown model preset"):
        model.get_preset("huge")
    with pytest.raises(model.ConfigError, match="unknown MASt3R config keys"):
        MASt3RConfig.from_dict({"depht": 3})
