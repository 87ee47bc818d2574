"""``bench/tuner_memory.py``: the saved-tensor count of one update under ``FakeTensorMode`` equals the count on real
tensors, and bf16 autocast and checkpointing lower it."""

from __future__ import annotations

import pytest
import torch

import model
from tests.bench_scripts import load_bench


def test_fake_count_equals_the_real_one_and_the_options_lower_it() -> None:
    bench = load_bench("tuner_memory")
    res = bench.run(preset="test-small", width=64, height=48, n_tokens=4, configs=["fp32", "bf16", "fp32+ckpt"])
    figs = res["configs"]
    fp32, bf16, ckpt = (figs[k]["saved_bytes"] for k in ("fp32", "bf16", "fp32+ckpt"))
    assert all(figs[k]["grad"] for k in figs)
    casts = figs["bf16"]["by_stage"]["weight casts"]  # bf16 copies of the frozen weights, held for the backward
    assert 0 < casts < bf16 and bf16 - casts < fp32 and ckpt < 0.5 * fp32
    assert "weight casts" not in figs["fp32"]["by_stage"]
    assert {"encoder", "decoder", "dpt head"} <= set(figs["fp32"]["by_stage"])
    assert figs["fp32+ckpt"]["by_stage"]["encoder (checkpoint inputs)"] > 0
    assert 0 < figs["fp32+ckpt"]["recompute_peak_bytes"] <= fp32
    assert res["weights"]["params"] == sum(p.numel() for p in model.MASt3R(model.get_preset("test-small")).parameters())
    torch.manual_seed(0)
    real = bench.measure_update(model.MASt3R(model.get_preset("test-small")).eval(), None, width=64, height=48,
                                n_tokens=4, overrides={})
    # the same bytes within 3 %: the losses' masked selections keep as many pixels as the confidences pass, which
    # depends on the (random) values, so the post-processing's share moves by up to ~2 % between runs; the network's
    # stages below are value-independent and must agree exactly
    assert real["saved_bytes"] == pytest.approx(fp32, rel=3e-2)
    assert set(real["by_stage"]) == set(figs["fp32"]["by_stage"])
    for stage in ("encoder", "decoder", "dpt head"):
        assert real["by_stage"][stage] == figs["fp32"]["by_stage"][stage], stage
