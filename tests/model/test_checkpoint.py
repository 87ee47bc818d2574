"""Checkpoint loading: official format, our safetensors format, and every bad-file case with its message."""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import pytest
import torch

import model
from model.checkpoint import normalise_state_dict

TINY_ARGS = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
             "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
             "conf_mode=('exp', 1, inf), enc_embed_dim=64, enc_depth=4, enc_num_heads=4, dec_embed_dim=48, "
             "dec_depth=10, dec_num_heads=4, two_confs=True, desc_conf_mode=('exp', 0, inf))")


@pytest.fixture(scope="module")
def tiny_state(tiny_dir):
    with torch.serialization.safe_globals([argparse.Namespace]):
        return torch.load(tiny_dir / "checkpoint.pth", weights_only=True)["model"]


def _save_official(path: Path, state, args_model: str = TINY_ARGS, **extra) -> Path:
    torch.save({"model": state, "args": argparse.Namespace(model=args_model, lr=1e-4), **extra}, path)
    return path


def test_official_manifest_keys_and_shapes(shared_dir):
    manifest = json.loads((shared_dir / "fixtures" / "mast3r_vitl_manifest.json").read_text())
    with torch.device("meta"):
        net = model.MASt3R(model.get_preset("official"))
    sd = net.state_dict()
    assert list(sd) == [e["key"] for e in manifest["entries"]]
    for e in manifest["entries"]:
        assert list(sd[e["key"]].shape) == e["shape"], e["key"]
        assert str(sd[e["key"]].dtype) == "torch." + e["dtype"]
    assert sum(p.numel() for p in net.parameters()) == manifest["total_parameters_unique"]
    cfg = model.checkpoint.config_from_official(model.checkpoint.parse_model_string(manifest["args_model_string"]))
    assert cfg == model.get_preset("official")


def test_fixture_config_from_args(tiny_dir):
    cfg, state = model.read_checkpoint(tiny_dir / "checkpoint.pth")
    assert cfg == model.get_preset("fixture-tiny")
    assert len(state) == 681


def test_load_is_frozen_eval_and_dtype(tiny_net64):
    assert tiny_net64.dtype == torch.float64 and not tiny_net64.training
    assert not any(p.requires_grad for p in tiny_net64.parameters())


def test_extra_top_level_keys_ignored_and_aliases_optional(tmp_path, tiny_state, tiny_net):
    no_alias = {k: v for k, v in tiny_state.items() if ".layer_rn." not in k}
    net = model.load_checkpoint(_save_official(tmp_path / "a.pth", no_alias, epoch=3, best_so_far=0.1))
    assert torch.equal(net.downstream_head1.dpt.scratch.layer2_rn.weight,
                       tiny_net.downstream_head1.dpt.scratch.layer2_rn.weight)


def test_args_as_dict_and_missing_model_string(tmp_path, tiny_state):
    p = tmp_path / "dict_args.pth"
    torch.save({"model": tiny_state, "args": {"model": TINY_ARGS}}, p)
    assert model.load_checkpoint(p).config == model.get_preset("fixture-tiny")
    torch.save({"model": tiny_state, "args": argparse.Namespace(lr=1.0)}, p)
    with pytest.raises(model.CheckpointError, match="no 'model' constructor string"):
        model.load_checkpoint(p)


def test_dec_blocks2_copied_when_absent(tmp_path, tiny_state):
    state = {k: v for k, v in tiny_state.items() if not k.startswith("dec_blocks2.")}
    net = model.load_checkpoint(_save_official(tmp_path / "d.pth", state))
    assert torch.equal(net.dec_blocks2[3].attn.qkv.weight, net.dec_blocks[3].attn.qkv.weight)


def test_missing_file(tmp_path):
    with pytest.raises(model.CheckpointError, match="not found"):
        model.load_checkpoint(tmp_path / "nope.pth")


def test_directory(tmp_path):
    with pytest.raises(model.CheckpointError, match="is a directory"):
        model.load_checkpoint(tmp_path)


def test_not_a_checkpoint(tmp_path):
    p = tmp_path / "notes.pth"
    p.write_text("hello, this is not a checkpoint\n")
    with pytest.raises(model.CheckpointError, match="not a PyTorch checkpoint"):
        model.load_checkpoint(p)
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    with pytest.raises(model.CheckpointError, match="empty"):
        model.load_checkpoint(empty)


def test_not_a_mast3r_dict(tmp_path, tiny_state):
    p = tmp_path / "sd.pth"
    torch.save(dict(tiny_state), p)  # a bare state dict, no args
    with pytest.raises(model.CheckpointError, match="expected a dict with 'model' and 'args'"):
        model.load_checkpoint(p)


def test_unsafe_pickle_refused(tmp_path):
    p = tmp_path / "evil.pth"
    torch.save({"model": {}, "args": argparse.Namespace(model=TINY_ARGS), "obj": Path("/")}, p)
    with pytest.raises(model.CheckpointError, match="weights-only load refused"):
        model.load_checkpoint(p)


class _RunsCode:
    """A pickled object whose loading would call a function (here a harmless one): what a malicious file does."""

    def __reduce__(self):
        return (os.getcwd, ())


def test_pickle_that_would_run_code_is_refused_as_such(tmp_path):
    p = tmp_path / "runs_code.pth"
    torch.save({"model": {}, "args": _RunsCode()}, p)
    with pytest.raises(model.CheckpointError, match="refused: loading it would execute code") as info:
        model.load_checkpoint(p)
    assert "truncated" not in str(info.value) and "corrupt" not in str(info.value)


def test_truncated(tmp_path, tiny_dir):
    data = (tiny_dir / "checkpoint.pth").read_bytes()
    p = tmp_path / "trunc.pth"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(model.CheckpointError, match="truncated"):
        model.load_checkpoint(p)


def test_wrong_architecture_missing_keys(tmp_path, tiny_state):
    state = {k: v for k, v in tiny_state.items() if not k.startswith("enc_blocks.3.")}
    with pytest.raises(model.CheckpointError, match=r"missing keys: enc_blocks\.3\.attn\.proj\.bias"):
        model.load_checkpoint(_save_official(tmp_path / "m.pth", state))


def test_wrong_architecture_unexpected_keys(tmp_path, tiny_state):
    state = dict(tiny_state, **{"prediction_head.weight": torch.zeros(3)})
    with pytest.raises(model.CheckpointError, match=r"unexpected keys: prediction_head\.weight"):
        model.load_checkpoint(_save_official(tmp_path / "u.pth", state))


def test_wrong_architecture_config_mismatch(tmp_path, tiny_state):
    p = _save_official(tmp_path / "w.pth", tiny_state, TINY_ARGS.replace("enc_depth=4", "enc_depth=5"))
    with pytest.raises(model.CheckpointError, match=r"missing keys: enc_blocks\.4\."):
        model.load_checkpoint(p)
    p = _save_official(tmp_path / "s.pth", tiny_state, TINY_ARGS.replace("dec_embed_dim=48", "dec_embed_dim=32"))
    with pytest.raises(model.CheckpointError, match="wrong architecture: mis-shaped entries"):
        model.load_checkpoint(p)


def test_wrong_architecture_other_model_class(tmp_path, tiny_state):
    p = _save_official(tmp_path / "c.pth", tiny_state, TINY_ARGS.replace("AsymmetricMASt3R", "AsymmetricCroCo3DStereo"))
    with pytest.raises(model.CheckpointError, match="only AsymmetricMASt3R"):
        model.load_checkpoint(p)


def test_non_float_weights(tmp_path, tiny_state):
    state = dict(tiny_state)
    state["enc_norm.weight"] = state["enc_norm.weight"].to(torch.int32)
    with pytest.raises(model.CheckpointError, match=r"non-float weights: enc_norm\.weight \(torch\.int32\)"):
        model.load_checkpoint(_save_official(tmp_path / "i.pth", state))


def test_alias_mismatch_refused(small_net):
    sd = dict(small_net.state_dict())
    key = "downstream_head1.dpt.scratch.layer1_rn.weight"
    sd["downstream_head1.dpt.scratch.layer_rn.0.weight"] = torch.zeros_like(sd[key])
    with pytest.raises(model.CheckpointError, match="should be the same tensor"):
        normalise_state_dict(small_net, sd)


def test_ours_roundtrip_bitwise(tmp_path, small_net):
    w, j = model.save_checkpoint(small_net, tmp_path / "net" / "small.safetensors")
    assert w.is_file() and j.is_file() and json.loads(j.read_text())["config"]["enc_depth"] == 3
    net = model.load_checkpoint(w)
    assert net.config == small_net.config
    for k, v in small_net.state_dict().items():
        assert torch.equal(v, net.state_dict()[k]), k
    img = torch.rand(1, 3, 32, 48) * 2 - 1
    assert torch.equal(net.pair(img, img)[0].pts3d, small_net.pair(img, img)[0].pts3d)


def test_ours_errors(tmp_path, small_net):
    w, j = model.save_checkpoint(small_net, tmp_path / "small.safetensors")
    data = w.read_bytes()
    trunc = tmp_path / "trunc.safetensors"
    trunc.write_bytes(data[: len(data) // 2])
    shutil.copy(j, trunc.with_suffix(".json"))
    with pytest.raises(model.CheckpointError, match="truncated"):
        model.load_checkpoint(trunc)
    lonely = tmp_path / "lonely.safetensors"
    shutil.copy(w, lonely)
    with pytest.raises(model.CheckpointError, match="config file .* is missing"):
        model.load_checkpoint(lonely)
    j.write_text("{not json")
    with pytest.raises(model.CheckpointError, match="not valid JSON"):
        model.load_checkpoint(w)
    j.write_text(json.dumps({"format": "online3r-mast3r", "format_version": 1, "config": {"enc_depht": 3}}))
    with pytest.raises(model.CheckpointError, match="unknown MASt3R config keys"):
        model.load_checkpoint(w)
    cfg = dict(small_net.config.to_dict(), enc_depth=4)
    j.write_text(json.dumps({"format": "online3r-mast3r", "format_version": 1, "config": cfg}))
    with pytest.raises(model.CheckpointError, match="missing keys"):
        model.load_checkpoint(w)
    with pytest.raises(model.CheckpointError, match="must end in .safetensors"):
        model.save_checkpoint(small_net, tmp_path / "x.pth")


def test_bad_dtype(tiny_dir):
    with pytest.raises(model.ModelInputError, match="floating"):
        model.load_checkpoint(tiny_dir / "checkpoint.pth", dtype=torch.int64)
