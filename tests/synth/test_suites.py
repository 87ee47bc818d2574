"""``online3r-synth --suite``: the named suites write their listed sequences, with fixed seeds and ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from evaluation.ply import read_ply
from frontend.sources import open_source
from synth.cli import main
from synth.families import FAMILIES
from synth.suites import SUITES, is_complete, suite_configs, write_suite


def test_suites_cover_the_shifts_the_issue_names():
    shift, indomain = SUITES["shift"], SUITES["indomain"]
    assert len(shift) >= 6 and len(indomain) >= 2
    fams = {q.family for q in shift if q.shift == "family"}
    assert fams == {"neon", "lowtex"} and all(FAMILIES[f].held_out for f in fams)
    focal = [q for q in shift if q.shift == "focal"]
    assert focal and all(q.hfov_deg != 65.0 and not FAMILIES[q.family].held_out for q in focal)
    assert all(not FAMILIES[q.family].held_out and q.hfov_deg == 65.0 for q in indomain)
    names = [q.name for q in (*shift, *indomain)]
    assert len(set(names)) == len(names)
    seeds = [(q.family, q.seed) for q in (*shift, *indomain)]
    assert len(set(seeds)) == len(seeds)  # no scene twice


@pytest.fixture(scope="module")
def tiny_shift(tmp_path_factory):
    root = tmp_path_factory.mktemp("shift")
    assert main(["--suite", "shift", "--out", str(root), "--frames", "4", "--width", "32", "--height", "24"]) == 0
    return root


def test_suite_writes_every_sequence_with_ground_truth(tiny_shift):
    for q in SUITES["shift"]:
        seq = tiny_shift / q.name
        for f in ("rgb.txt", "depth.txt", "groundtruth.txt", "calibration.yaml", "gt.ply", "scene.yaml"):
            assert (seq / f).is_file(), f"{q.name}/{f}"
        assert not (seq / "video.mp4").exists()  # no video unless --video
        meta = yaml.safe_load((seq / "scene.yaml").read_text())
        assert (meta["seed"], meta["family"], meta["frames"], meta["width"], meta["height"], meta["hfov_deg"]) == (
            q.seed, q.family, 4, 32, 24, q.hfov_deg)
        recs = list(open_source(seq))
        assert len(recs) == 4 and recs[0].depth is not None and recs[0].T_world_cam is not None
        fx = recs[0].intrinsics.fx
        assert fx == pytest.approx(16 / np.tan(np.deg2rad(q.hfov_deg) / 2), rel=1e-6)
        assert len(read_ply(seq / "gt.ply")[0]) > 20


def test_suite_is_deterministic_and_keeps_complete_sequences(tiny_shift, tmp_path):
    again = tmp_path / "again"
    write_suite("shift", again, frames=4, width=32, height=24)
    for q in SUITES["shift"]:
        assert (again / q.name / "groundtruth.txt").read_text() == (tiny_shift / q.name / "groundtruth.txt").read_text()
        a = sorted((again / q.name / "rgb").iterdir())
        b = sorted((tiny_shift / q.name / "rgb").iterdir())
        assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    # a second call keeps what is complete; another frame count is not complete
    assert write_suite("shift", again, frames=4, width=32, height=24) == [None] * len(SUITES["shift"])
    cfg = suite_configs("shift", again, frames=5, width=32, height=24)[0]
    assert not is_complete(cfg)
    assert is_complete(suite_configs("shift", again, frames=4, width=32, height=24)[0])


def test_suite_bad_input_is_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--suite", "nope", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert main(["--suite", "indomain", "--out", str(tmp_path / "x"), "--frames", "0"]) == 2
    (tmp_path / "file").write_text("")
    assert main(["--suite", "indomain", "--out", str(tmp_path / "file"), "--frames", "2", "--width", "32",
                 "--height", "24"]) == 2
    assert "not a folder" in capsys.readouterr().err
