"""bench/app.py refuses a case it cannot run (exit code 2, a message naming the case) before starting any run."""

from __future__ import annotations

import pytest

from tests.bench_scripts import load_bench


@pytest.fixture(scope="module")
def bench():
    return load_bench("app")


@pytest.mark.parametrize("case", ["full/noviewer/eagr", "full", "fast/noviewer", "off/headless", "off/viewer/eager/x",
                                  "full/noviewer/tuning.nope=1", "full/noviewer/eager/tuning.duty_cycle=2",
                                  "full/noviewer/duty_cycle=0.3"])
def test_a_bad_case_exits_2_with_its_name(bench, case, capsys, tmp_path):
    assert bench.main(["--cases", "off/noviewer", case, "--out", str(tmp_path)]) == 2
    assert repr(case) in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran
