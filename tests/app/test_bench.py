"""online3r-bench on suite roots laid out like the official downloads (built from the shared excerpts)."""

from __future__ import annotations

import json

import pytest
import yaml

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


def _check_row_figures(r: dict, run_dir) -> None:
    """Bounds on a bench row's figures that hold for the oracle's runs (the TUM case's ATE bound), and the per-frame
    tracker time against the run's summary (its stage seconds over its frames, not the figure the row copied)."""
    assert r["ate_rmse"] < 1e-3, r  # the oracle's exact depth and poses
    if r.get("accuracy") is not None:
        assert 0 <= r["accuracy"] < 0.02 and 0 <= r["completion"] < 0.3, r  # metres; six frames see part of the scene
        assert r["chamfer"] == pytest.approx((r["accuracy"] + r["completion"]) / 2), r
    summ = json.loads((run_dir / "summary.json").read_text())
    tracker_s = summ["stage_seconds"]["tracker_total"]
    assert r["tracker_ms"] == pytest.approx(1000 * tracker_s / summ["frames"], abs=0.02), (r["tracker_ms"], summ)
    assert 0 < tracker_s <= summ["wall_seconds"]
    for role, mib in r["peak_private_mib"].items():  # a Python process with torch: tens to hundreds of MiB
        assert 30 < mib < 4096, (role, mib)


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
        assert "| tracker ms/frame |" in md and "| peak MiB (largest process) |" in md
        for r in res["rows"]:  # single-process: the app process is the whole run
            assert r["tracker_ms"] > 0 and r["ms_per_frame"]["tracker_total"] == r["tracker_ms"]
            assert r["peak_private_mib"]["app"] > 0 and r["peak_mib"] == max(r["peak_private_mib"].values())
            _check_row_figures(r, out / r["sequence"])
            assert f"- {r['sequence']}: ms/frame " in md
        if suite == "7scenes":
            assert "| Acc |" in md and "redkitchen" in md
            assert all(r["accuracy"] is not None for r in res["rows"])  # scored against the ground-truth mesh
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


@pytest.mark.slow
def test_bench_modes_on_a_tiny_synthetic_suite(tmp_path, capsys):
    from synth.suites import write_suite

    root = tmp_path / "shift"
    write_suite("shift", root, frames=8, width=64, height=48)
    cfg = write_config(tmp_path / "c.yaml", tuning=None)
    plain = yaml.safe_load(cfg.read_text())
    del plain["model"]["image_size"]  # the synthetic suites' default: the sequences' own size
    cfg.write_text(yaml.safe_dump(plain))
    out = tmp_path / "res"
    code = main(["shift", str(root), "--predictor", "oracle", "--calibrated", "--max-frames", "6", "--config",
                 str(cfg), "--out", str(out), "--sequences", "neon-11", "wide-office-32", "--modes", "off", "full",
                 "second"])
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["modes"] == ["off", "full", "second"] and res["calibrated"] is True and res["tuner_nice"] == 10
    # interleaved per sequence, in run order
    assert [(r["sequence"], r["mode"]) for r in res["rows"]] == [
        ("neon-11", "off"), ("neon-11", "full"), ("neon-11", "second"),
        ("wide-office-32", "off"), ("wide-office-32", "full"), ("wide-office-32", "second")]
    for r in res["rows"]:
        assert r["exit_code"] == 0 and r["frames"] == 6 and r["tracked"] == 1.0
        assert r["ate_rmse"] is not None and r["ate_pct"] == pytest.approx(100 * r["ate_rmse"]
                                                                            / r["trajectory_length"])
        assert r["fps_vs_off"] == pytest.approx(r["fps"] / next(
            x["fps"] for x in res["rows"] if x["sequence"] == r["sequence"] and x["mode"] == "off"))
        assert {"accuracy", "completion", "chamfer"} <= set(r), r
        run = out / r["sequence"] / r["mode"]
        _check_row_figures(r, run)
        summ = json.loads((run / "summary.json").read_text())
        assert summ["config"]["model"]["image_size"] == 0  # the suites' own size, the demo network's
        assert summ["config"]["tuning"]["mode"] == ("off" if r["mode"] == "off" else "full")
        if r["mode"] == "second":  # started from the prompt the full run saved
            assert summ["config"]["model"]["prompt"] == str(out / r["sequence"] / "full" / "prompt.safetensors")
        else:
            assert summ["config"]["model"]["prompt"] is None
        assert {"app", "ingest", "tracker", "backend"} <= set(r["peak_private_mib"])  # every process's peak
        assert r["tracker_ms"] > 0
        if r["mode"] != "off":
            assert "tuner" in r["peak_private_mib"]
            assert r["tuner_nice"] == 10 and r["tuning_steps"] > 0  # the tuner ran, at the default niceness
    avg = res["average"]
    assert set(avg) == {"off", "full", "second"}
    assert avg["full"]["ate_rmse_n"] == 2 and avg["full"]["ate_rmse"] == pytest.approx(
        sum(r["ate_rmse"] for r in res["rows"] if r["mode"] == "full") / 2)
    assert "ate_rmse_vs_off" in avg["full"] and avg["off"]["fps_vs_off"] == pytest.approx(1.0)
    md = (out / "results.md").read_text()
    assert md.count("| neon-11 |") == 3 and "| full, 2nd pass |" in md and "ATE vs off" in md
    assert "- neon-11 / full, 2nd pass: ms/frame " in md and "peak private MiB " in md
    assert "not found under the root" not in md
    assert "| tuning | ATE (m) |" in capsys.readouterr().out


def test_bench_modes_bad_input_is_exit_2(tmp_path):
    (tmp_path / "r").mkdir()
    assert main(["tum", str(tmp_path / "r"), "--build"]) == 2  # --build is for the synthetic suites
    assert main(["shift", str(tmp_path / "r"), "--predictor", "oracle"]) == 2  # nothing rendered there
    assert main(["shift", str(tmp_path / "r"), "--modes", "second", "full"]) == 2  # second needs full first


def test_an_interrupted_run_stops_the_table(tmp_path, monkeypatch):
    import app.run
    from synth.suites import write_suite

    root = tmp_path / "indomain"
    write_suite("indomain", root, frames=3, width=32, height=24)
    calls = []

    def interrupted(cfg):
        calls.append(cfg.tuning.mode)
        return 130  # the app caught Ctrl-C and stopped its run

    monkeypatch.setattr(app.run, "run", interrupted)
    assert main(["indomain", str(root), "--predictor", "oracle", "--out", str(tmp_path / "o"), "--modes", "off",
                 "full"]) == 130
    assert calls == ["off"]  # no further run after the interrupted one


def test_bench_upper_row_tunes_full_on_the_ground_truth_target(tmp_path, monkeypatch, capsys):
    import app.run
    from synth.suites import write_suite

    root = tmp_path / "shift"
    write_suite("shift", root, frames=3, width=32, height=24)
    runs = []

    def record(cfg):
        runs.append((cfg.tuning.mode, cfg.tuning.target))
        return 0  # no summary.json: rows without figures

    monkeypatch.setattr(app.run, "run", record)
    out = tmp_path / "o"
    assert main(["shift", str(root), "--predictor", "oracle", "--out", str(out), "--sequences", "neon-11",
                 "--modes", "off", "full", "upper"]) == 0
    assert runs == [("off", "fused"), ("full", "fused"), ("full", "ground_truth")]
    res = json.loads((out / "results.json").read_text())
    assert [r["mode"] for r in res["rows"]] == ["off", "full", "upper"] and set(res["average"]) == {"off", "full",
                                                                                                     "upper"}
    assert "| neon-11 | full on ground truth |" in (out / "results.md").read_text()
    (tmp_path / "tum").mkdir()
    capsys.readouterr()
    assert main(["tum", str(tmp_path / "tum"), "--modes", "off", "upper"]) == 2  # no exact depth there
    assert "--modes upper tunes on exact ground-truth depth" in capsys.readouterr().err
