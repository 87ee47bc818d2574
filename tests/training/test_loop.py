import json

import pytest
import torch

from model.checkpoint import load_checkpoint
from training.checkpoint import export_weights, load_train_checkpoint
from training.config import TrainConfig
from training.data import CurriculumConfig
from training.loop import train
from training.presets import TRAIN_PRESETS


def _cfg(pool, out, steps, **kw):
    return TrainConfig(pool=str(pool), out=str(out), preset="demo-tiny", steps=steps, batch=2, warmup=1,
                       desc_samples=16, ckpt_every=100, log_every=1, progress=False,
                       curriculum=CurriculumConfig(start=0.5, full_at=0.5), **kw)


def test_resumed_training_equals_an_uninterrupted_run(tiny_pool, tmp_path):
    straight = train(_cfg(tiny_pool, tmp_path / "a", 4))
    assert straight["step"] == 4 and straight["pairs_seen"] == 8
    train(_cfg(tiny_pool, tmp_path / "b", 4, stop_at=2))
    state = load_train_checkpoint(tmp_path / "b" / "last.pt")
    assert state["step"] == 2 and len(state["history"]) == 2
    resumed = train(_cfg(tiny_pool, tmp_path / "b", 4))  # same folder: resumes from last.pt
    assert resumed["origin"].startswith("resumed")
    a = load_train_checkpoint(tmp_path / "a" / "last.pt")
    b = load_train_checkpoint(tmp_path / "b" / "last.pt")
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert a["history"][-1]["loss"] == b["history"][-1]["loss"]
    rows = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert rows[0]["event"] == "start" and {"loss", "regr", "nce", "acc", "pairs_per_s"} <= set(rows[-1])


def test_training_lowers_the_loss_on_a_tiny_pool(tiny_pool, tmp_path):
    out = train(_cfg(tiny_pool, tmp_path / "c", 16, lr=2e-3, seed=1))
    hist = load_train_checkpoint(tmp_path / "c" / "last.pt")["history"]
    first = sum(r["loss"] for r in hist[:5]) / 5
    last = sum(r["loss"] for r in hist[-5:]) / 5
    assert out["step"] == 16 and last < first


def test_export_round_trips_through_the_model_loader_and_training_restarts_from_it(tiny_pool, tmp_path):
    train(_cfg(tiny_pool, tmp_path / "d", 1))
    state = load_train_checkpoint(tmp_path / "d" / "last.pt")
    from model.config import MASt3RConfig
    from model.network import MASt3R

    net = MASt3R(MASt3RConfig.from_dict(state["model_config"]))
    net.load_state_dict(state["model"])
    w, meta = export_weights(net, tmp_path / "w" / "demo.safetensors", extra={"step": 1})
    loaded = load_checkpoint(w)
    assert loaded.config == TRAIN_PRESETS["demo-tiny"]
    assert json.loads(meta.read_text())["training"] == {"step": 1}
    for k, v in loaded.state_dict().items():
        assert torch.allclose(v, net.state_dict()[k].half().float()), k
    again = train(_cfg(tiny_pool, tmp_path / "e", 1, init_weights=str(w)))
    assert "fresh optimizer" in again["origin"]


def test_init_from_copies_the_matching_tensors_into_a_new_preset(tiny_pool, tmp_path):
    train(_cfg(tiny_pool, tmp_path / "a", 1))
    src = load_train_checkpoint(tmp_path / "a" / "last.pt")["model"]
    out = train(TrainConfig(pool=str(tiny_pool), out=str(tmp_path / "b"), preset="demo-tiny-pix", steps=1, batch=2,
                            warmup=0, lr=1e-12, desc_samples=16, progress=False,
                            init_from=str(tmp_path / "a" / "last.pt")))
    assert "tensors copied from" in out["origin"]
    got = load_train_checkpoint(tmp_path / "b" / "last.pt")["model"]
    assert any(k.startswith("pixel_stem.") for k in got)
    key = "enc_blocks.0.attn.qkv.weight"
    assert torch.allclose(got[key], src[key], atol=1e-6)  # copied (a 1e-12 step leaves it in place)
    with pytest.raises(ValueError, match="at most one of init_weights and init_from"):
        TrainConfig(init_weights="a.safetensors", init_from="b.pt")
