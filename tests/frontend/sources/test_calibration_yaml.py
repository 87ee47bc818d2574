"""Calibration YAML files."""

from __future__ import annotations

import pytest

from frontend.sources import SourceError
from frontend.sources.calibration import load_calibration, save_calibration
from geometry.camera import Intrinsics


def test_both_layouts(tmp_path):
    a = tmp_path / "a.yaml"
    a.write_text("fx: 500\nfy: 501.5\ncx: 320\ncy: 240\ndistortion: [0.1, 0.0, 0.0, 0.0, 0.01]\n")
    c = load_calibration(a)
    assert (c.fx, c.fy, c.distortion, c.width) == (500.0, 501.5, (0.1, 0.0, 0.0, 0.0, 0.01), None)
    assert c.intrinsics(width=640, height=480) == Intrinsics(500, 501.5, 320, 240, 640, 480, c.distortion)
    b = tmp_path / "b.yaml"
    b.write_text("%YAML:1.0\nwidth: 640\nheight: 480\ncalibration: [517.3, 516.5, 318.6, 255.3, 0.26, -0.95, "
                 "-0.005, 0.003, 1.16]\n")
    c = load_calibration(b)
    assert (c.fx, c.cy, c.width, c.height, len(c.distortion)) == (517.3, 255.3, 640, 480, 5)


def test_round_trip(tmp_path):
    intr = Intrinsics(100.0, 101.0, 50.5, 40.5, 101, 81, (0.01, 0.02, 0.0, 0.0))
    save_calibration(tmp_path / "c.yaml", intr)
    assert load_calibration(tmp_path / "c.yaml").intrinsics(width=1, height=1) == intr


@pytest.mark.parametrize("text,match", [
    ("fx: 1\nfy: 1\ncx: 1\n", "missing cy"),
    ("fx: one\nfy: 1\ncx: 1\ncy: 1\n", "must be a number"),
    ("fx: -5\nfy: 1\ncx: 1\ncy: 1\n", "positive"),
    ("fx: 1\nfy: 1\ncx: 1\ncy: 1\ndistortion: [1, 2, 3]\n", "distortion coefficients"),
    ("fx: 1\nfy: 1\ncx: 1\ncy: 1\nwidth: 10\n", "both width and height"),
    ("calibration: [1, 2]\n", "calibration"),
    ("- just\n- a list\n", "expected a mapping"),
    ("fx: [unclosed\n", "cannot parse"),
    ("!!python/object/apply:os.system ['true']\n", "cannot parse"),
])
def test_bad_files(tmp_path, text, match):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(SourceError, match=match):
        load_calibration(p)


def test_missing_file(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        load_calibration(tmp_path / "none.yaml")
