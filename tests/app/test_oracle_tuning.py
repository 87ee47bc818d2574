"""``--predictor oracle`` without ``--tuning`` runs with tuning off and says so first; an explicit ``--tuning`` wins."""

from __future__ import annotations

import pytest

from tests.app.helpers import run_app, summary, write_config


@pytest.mark.parametrize("tuning", [None, "full"])
def test_oracle_defaults_to_tuning_off(tmp_path, kitchen, capfd, tuning):
    out = tmp_path / "out"
    args = ["--dataset", str(kitchen), "--max-frames", "6", "--predictor", "oracle", "--no-viewer", "--out", str(out),
            "--config", str(write_config(tmp_path / "c.yaml", tuning=None))]
    if tuning is not None:
        args += ["--tuning", tuning]
    code = run_app(args)
    err = capfd.readouterr().err
    assert code == 0, err
    s = summary(out)
    assert s["frames"] == 6 and s["frames_sent"] == s["frames_received"] == 6
    if tuning is None:
        assert s["tuning_mode"] == "off" and "tuner" not in s["roles"] and s["config"]["tuning"]["mode"] == "off"
        assert "tuning is off by default with the oracle predictor" in err.strip().splitlines()[0]
    else:
        assert s["tuning_mode"] == "full" and "tuner" in s["roles"] and s["workers"]["tuner"]["versions"] >= 1
        assert "tuning is off" not in err
