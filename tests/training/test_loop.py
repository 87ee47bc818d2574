import json
import math

import pytest
import torch

from model.checkpoint import load_checkpoint
from training.checkpoint import export_weights, load_train_checkpoint
from training.config import TrainConfig
from training.data import CurriculumConfig
from training.loop import forward_context, fp32_view, train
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


def test_bf16_training_has_finite_fp32_losses_fp32_state_and_is_recorded(tiny_pool, tmp_path):
    fp32 = train(_cfg(tiny_pool, tmp_path / "f32", 3))
    bf16 = train(_cfg(tiny_pool, tmp_path / "bf16", 3, bf16=True))
    state = load_train_checkpoint(tmp_path / "bf16" / "last.pt")
    assert state["train_config"]["bf16"] is True
    assert load_train_checkpoint(tmp_path / "f32" / "last.pt")["train_config"]["bf16"] is False
    assert all(v.dtype == torch.float32 for v in state["model"].values() if v.is_floating_point())
    rows = state["history"]
    assert len(rows) == 3 and all(math.isfinite(r[k]) for r in rows for k in ("loss", "regr", "nce"))
    # the same first batch and initialisation: bf16 changes the loss by round-off only, but it does change it
    first32, first16 = fp32["last"], bf16["last"]
    assert first16["loss"] != first32["loss"]
    assert abs(first16["loss"] - first32["loss"]) < 0.05 * abs(first32["loss"])
    resumed = train(_cfg(tiny_pool, tmp_path / "bf16", 4, bf16=True))  # a bf16 run resumes like any other
    assert resumed["origin"].startswith("resumed") and resumed["step"] == 4
    with pytest.raises(ValueError, match="at most one of amp"):
        TrainConfig(amp=True, bf16=True)


def test_forward_context_and_fp32_view():
    cfg = TrainConfig(bf16=True)
    lin = torch.nn.Linear(4, 4)
    with forward_context(cfg, torch.device("cpu")):
        y = lin(torch.randn(2, 4))
    assert y.dtype == torch.bfloat16
    with forward_context(TrainConfig(), torch.device("cpu")):
        assert lin(torch.randn(2, 4)).dtype == torch.float32

    class _View:
        pts3d = torch.zeros(1, 2, 2, 3, dtype=torch.bfloat16)
        conf = torch.ones(1, 2, 2, dtype=torch.bfloat16)
        desc = torch.zeros(1, 2, 2, 8, dtype=torch.bfloat16)
        desc_conf = torch.ones(1, 2, 2)

    out = fp32_view(_View())
    assert set(out) == {"pts3d", "conf", "desc", "desc_conf"}
    assert all(v.dtype == torch.float32 for v in out.values())
    assert out["desc_conf"] is _View.desc_conf  # fp32 tensors pass through untouched (the fp32 path is unchanged)


def test_prompt_prob_runs_steps_with_the_zero_prompt(tiny_pool, tmp_path, monkeypatch):
    from model.network import MASt3R

    seen = []
    real = MASt3R.pair

    def spy(self, img1, img2, *, prompt=None, prompt_version=None):
        seen.append(prompt is not None and bool((prompt == 0).all()))
        return real(self, img1, img2, prompt=prompt, prompt_version=prompt_version)

    monkeypatch.setattr(MASt3R, "pair", spy)
    train(_cfg(tiny_pool, tmp_path / "p", 12, prompt_prob=0.5))
    assert 0 < sum(seen) < len(seen) == 12  # some steps with the zero prompt, some without
    seen.clear()
    train(_cfg(tiny_pool, tmp_path / "q", 3))
    assert seen == [False] * 3
    with pytest.raises(ValueError, match="prompt_prob"):
        _cfg(tiny_pool, tmp_path / "r", 1, prompt_prob=1.5)
