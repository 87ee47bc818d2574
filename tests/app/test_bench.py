"""online3r-bench on suite roots laid out like the official downloads (built from the shared excerpts)."""

from __future__ import annotations

import json

import pytest

from app.bench import SUITES, find_sequences, main
from tests.app.helpers import write_config


@pytest.fixture
def roots(tmp_path, shared_dir, kitchen):
    tum = shared_dir / "data" / "tum_fr3_long_office_household_excerpt"
    t = tmp_path / "tum"
    t.mkdir()
    for name in ("rgbd_dataset_freiburg1_desk", "rgbd_dataset_freiburg1_xyz"):
        (t / name).symlink_to(tum, target_is_directory=True)
    s = tmp_path / "7scenes"
    s.mkdir()
    (s / "redkitchen").symlink_to(kitchen, target_is_directory=True)
    return t, s


def test_find_sequences_reports_missing(roots):
    tum, seven = roots
    present, missing = find_sequences(SUITES["tum"], tum)
    assert [n for n, _ in present] == ["rgbd_dataset_freiburg1_desk", "rgbd_dataset_freiburg1_xyz"]
    assert len(missing) == 7 and "rgbd_dataset_freiburg1_360" in missing
    present, _ = find_sequences(SUITES["7scenes"], seven)
    assert present[0][1].name == "seq-01"


@pytest.mark.slow
def test_bench_tum_and_7scenes_tables(tmp_path, roots, capsys):
    tum, seven = roots
    cfg = write_config(tmp_path / "c.yaml")
    for suite, root in (("tum", tum), ("7scenes", seven)):
        out = tmp_path / f"res_{suite}"
        code = main([suite, str(root), "--predictor", "oracle", "--single-process", "--max-frames", "6",
                     "--config", str(cfg), "--out", str(out)])
        assert code == 0
        res = json.loads((out / "results.json").read_text())
        assert all(r["exit_code"] == 0 and r["frames"] == 6 for r in res["rows"])
        assert res["average"]["ate_rmse"] is not None and res["average"]["ate_rmse"] < 1e-3
        md = (out / "results.md").read_text()
        assert "| ATE (m) |" in md and "| frames/s |" in md and "avg" in md
        if suite == "7scenes":
            assert "| Acc |" in md and "redkitchen" in md
        else:
            assert "desk" in md and "not found under the root" in md
    printed = capsys.readouterr().out
    assert printed.count("| ATE (m) |") == 2


def test_bench_bad_input_is_exit_2(tmp_path):
    assert main(["tum", str(tmp_path / "nope")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["tum", str(tmp_path / "empty"), "--predictor", "oracle"]) == 2
    with pytest.raises(SystemExit) as e:
        main(["bogus", str(tmp_path)])
    assert e.value.code == 2
