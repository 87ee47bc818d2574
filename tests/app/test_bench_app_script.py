"""bench/app.py refuses a case it cannot run (exit code 2, a message naming the case) before starting any run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_app", REPO / "bench" / "app.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_app"] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("case", ["full/noviewer/eagr", "full", "fast/noviewer", "off/headless", "off/viewer/eager/x"])
def test_a_bad_case_exits_2_with_its_name(bench, case, capsys, tmp_path):
    assert bench.main(["--cases", "off/noviewer", case, "--out", str(tmp_path)]) == 2
    assert repr(case) in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran
