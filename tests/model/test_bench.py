"""bench/model.py: runs, prints its table, and turns bad input into exit code 2 with a one-line message."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_model", REPO / "bench" / "model.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_model"] = module
    spec.loader.exec_module(module)
    return module


def test_quick_small_preset_runs(bench, capsys):
    rc = bench.main(["--quick", "--presets", "test-small", "--sizes", "64x48", "--warmup", "0"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    assert "fwd ms" in out[1] and out[-1].startswith("test-small") and "64x48" in out[-1]


def test_flop_count_matches_research_note(bench):
    # mast3r_model.md §9: 2,037.17 GFLOP for the official 512x384 pair; our DPT applies each fusion block's 1x1
    # out_conv before its x2 upsampling (same result, 1/4 of that conv's FLOPs), which saves 12.8 GFLOP.
    import model

    assert abs(bench.pair_gflop(model.get_preset("official"), 512, 384) - 2024.34) < 0.01


@pytest.mark.parametrize("args, match", [
    (["--sizes", "100x50", "--presets", "test-small"], "multiples of 16"),
    (["--presets", "huge"], "unknown model preset"),
    (["--reps", "0", "--presets", "test-small"], "--reps must be positive"),
])
def test_bad_input_returns_2(bench, capsys, args, match):
    assert bench.main(args) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1


def test_cli_bad_checkpoint_exit_code_2(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_text("nope")
    out = subprocess.run([sys.executable, str(REPO / "bench" / "model.py"), "--checkpoint", str(bad)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "not a PyTorch checkpoint" in out.stderr and "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0
