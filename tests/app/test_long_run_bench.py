"""bench/long_run.py: renders and tiles its loop, runs it with telemetry and prints the per-block table and the growth
figures; the app's telemetry file carries every process's private memory."""

from __future__ import annotations

import json

import pytest

from app.telemetry import read_telemetry
from tests.bench_scripts import load_bench


@pytest.fixture(scope="module")
def bench():
    return load_bench("long_run")


@pytest.mark.timeout(300)
def test_long_run_prints_blocks_and_growth(bench, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--frames", "60", "--lap", "40", "--every", "10", "--block", "20", "--compare-first", "20",
            "--width", "64", "--height", "48", "--cache", str(tmp_path / "cache"), "--out", str(out)]
    assert bench.main(argv) == 0
    text = capsys.readouterr().out
    lines = read_telemetry(out)
    assert [ln["frames"] for ln in lines] == [10, 20, 30, 40, 50, 60]
    assert {"app", "tracker", "backend", "ingest"} <= set(lines[-1]["private_bytes"])
    assert all(v > 0 for v in lines[-1]["private_bytes"].values())
    assert lines[-1]["buffer_bytes"] > 0
    table = [ln for ln in text.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert [int(row.split("|")[1]) for row in table] == [20, 40, 60]
    assert "KiB per added keyframe" in text and "drain cut at the end: no" in text
    res = json.loads((out / "long_run.json").read_text())
    assert res["frames"] == 60 and res["exit_code"] == 0 and res["keyframes"] >= 2
    g = res["growth"]
    assert g["first_frames"] == 20 and g["end_frames"] == 60
    # the tiled sequence walks the 40-frame lap again: frame 40 is frame 0's image, with its own timestamp
    seq = next((tmp_path / "cache").glob("*/seq_60"))
    rgb = [ln.split() for ln in (seq / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(rgb) == 60 and (seq / rgb[40][1]).resolve() == (seq / rgb[0][1]).resolve()
    assert rgb[40][0] != rgb[0][0]


def test_bad_arguments_exit_2(bench, tmp_path, capsys):
    assert bench.main(["--frames", "100", "--compare-first", "150", "--cache", str(tmp_path)]) == 2
    assert "--compare-first" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
