"""bench/model.py: runs, prints its table, and turns bad input into exit code 2 with a one-line message."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.bench_scripts import load_bench

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    return load_bench("model")


def test_quick_small_preset_runs(bench, capsys):
    rc = bench.main(["--quick", "--presets", "test-small", "--sizes", "64x48", "--warmup", "0"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    assert "fwd ms" in out[1] and out[-1].startswith("test-small") and "64x48" in out[-1]


def _official_pair_macs(*, dpt_out_conv_before_upsampling: bool) -> int:
    """Multiply-adds of one official 512x384 pair forward, by the hand count of ../shared/research/mast3r_model.md
    §9 (N = 768 tokens, encoder D = 1024, decoder d = 768, a 256-wide DPT on the 4 hook resolutions)."""
    n, D, d = 768, 1024, 768
    encoder = n * 768 * D + 24 * (12 * n * D * D + 2 * n * n * D)  # patch embed + 24 blocks (linear + attention)
    decoder = 2 * n * 1024 * 768 + 12 * 2 * (16 * n * d * d + 4 * n * n * d)  # embed + 12 blocks per side
    local_mlp = n * (1792 * 7168 + 7168 * 6400)
    grid = [(96, 128), (48, 64), (24, 32), (12, 16)]  # DPT layer1..4 (x4, x2, x1, /2 of the 24x32 tokens)
    act = (n * 1024 * 96 + n * 96 * 96 * 16 + n * 768 * 192 + n * 192 * 192 * 4 + n * 768 * 384 + n * 768 * 768
           + 12 * 16 * 768 * 768 * 9)  # act_postprocess: 1x1 projections, transposed convs, the stride-2 conv
    layer_rn = sum(h * w * c * 256 * 9 for (h, w), c in zip(grid, (96, 192, 384, 768), strict=True))
    rcu = 2 * 9 * 256 * 256  # one residual conv unit per pixel: two 3x3 256->256 convs
    refine_rcus = 12 * 16 * rcu + sum(2 * h * w * rcu for h, w in grid[:3])  # refinenet4 has one RCU, others two
    # each fusion block's 1x1 256->256 out_conv: official after its x2 upsampling, ours before (same result)
    scale = 1 if dpt_out_conv_before_upsampling else 4
    out_conv = sum(scale * h * w * 256 * 256 for h, w in grid)
    output_head = 192 * 256 * 256 * 128 * 9 + 384 * 512 * 128 * 128 * 9 + 384 * 512 * 128 * 4
    head = local_mlp + act + layer_rn + refine_rcus + out_conv + output_head
    return 2 * encoder + decoder + 2 * head


def test_flop_count_matches_research_note(bench):
    import model

    # the note's own total (2,037.17 GFLOP) is reproduced by the formula: the formula is the note's count
    assert round(2 * _official_pair_macs(dpt_out_conv_before_upsampling=False) / 1e9, 2) == 2037.17
    # our DPT applies each out_conv before upsampling: 1/4 of those FLOPs, 12.8 GFLOP less per pair
    expected = 2 * _official_pair_macs(dpt_out_conv_before_upsampling=True) / 1e9
    assert 2037.17 - expected == pytest.approx(12.83, abs=0.01)
    assert bench.pair_gflop(model.get_preset("official"), 512, 384) == pytest.approx(expected, abs=1e-6)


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
