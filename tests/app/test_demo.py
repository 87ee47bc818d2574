"""--demo: the bundled sequence from app.demo; the oracle predictor until the demo network exists, said plainly."""

from __future__ import annotations

from app import demo
from tests.app.helpers import run_app, summary, write_config


def test_demo_missing_is_a_clear_exit_2(tmp_path, monkeypatch, capfd):
    monkeypatch.setattr(demo, "DEMO_SEQUENCE", tmp_path / "absent")
    code = run_app(["--demo", "--no-viewer", "--out", str(tmp_path / "o")])
    err = capfd.readouterr().err
    assert code == 2 and "demo sequence is not installed" in err and "Traceback" not in err


def test_demo_runs_the_oracle_and_says_so(tmp_path, monkeypatch, kitchen, capfd):
    seq = tmp_path / "demo_seq"
    seq.symlink_to(kitchen, target_is_directory=True)
    monkeypatch.setattr(demo, "DEMO_SEQUENCE", seq)
    monkeypatch.setattr(demo, "DEMO_CHECKPOINT", tmp_path / "no_network.safetensors")
    out = tmp_path / "o"
    code = run_app(["--demo", "--no-viewer", "--single-process", "--max-frames", "6", "--out", str(out),
                    "--config", str(write_config(tmp_path / "c.yaml"))])
    err = capfd.readouterr().err
    assert code == 0, err
    assert "ORACLE predictor" in err
    s = summary(out)
    assert s["predictor"] == "oracle" and s["frames"] == 6 and any("ORACLE" in n for n in s["notes"])
