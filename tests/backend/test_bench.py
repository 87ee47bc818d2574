"""bench/backend.py: runs on a tiny problem, prints its table (with the reference solver side by side) and turns
bad input into exit code 2."""

from __future__ import annotations

import pytest

from tests.bench_scripts import load_bench


@pytest.fixture(scope="module")
def bench():
    return load_bench("backend")


def test_tiny_run_with_reference(bench, capsys):
    rc = bench.main(["--sizes", "16x12", "--keyframes", "6", "--max-pixels", "all", "40", "--iters", "3",
                     "--repeats", "1", "--threads", "1", "--reference", "--clock", "cpu"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    assert "ms/opt" in out[1] and "ref_ms" in out[1]
    rows = [line.split() for line in out[2:]]
    assert [r[4] for r in rows] == ["all", "40"]
    assert rows[0][10] == "-" and float(rows[1][10]) >= 0.0  # dev_vs_all of the capped solve
    assert all(float(r[-1]) < 1e-3 for r in rows)  # same poses as the reference solver


def test_windowed_rows_solve_fewer_keyframes(bench, capsys):
    rc = bench.main(["--sizes", "16x12", "--keyframes", "12", "--max-pixels", "40", "--iters", "2",
                     "--repeats", "1", "--threads", "1", "--window", "4", "20", "--clock", "cpu"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and "x_full" in out[1]
    rows = [line.split() for line in out[2:]]
    assert [r[5] for r in rows] == ["all", "4"]  # a window of 20 covers the 12 keyframes: no row of its own
    assert int(rows[1][2]) < int(rows[0][2]) and int(rows[1][3]) < int(rows[0][3])  # edges, correspondences


@pytest.mark.parametrize("args", [["--sizes", "16by12"], ["--keyframes", "x"]])
def test_bad_input_exits_2(bench, args):
    with pytest.raises(SystemExit) as exc:
        bench.main(args)
    assert exc.value.code == 2
