"""``bench/gpu_check.py``: the whole check at test size on the CPU passes step by step, a failing step fails alone,
and bad arguments exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.bench_scripts import REPO, load_bench

SCRIPT = REPO / "bench" / "gpu_check.py"


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
@pytest.mark.timeout(1700)
def test_tiny_check_on_the_cpu_passes_every_step(tmp_path: Path, shared_dir: Path) -> None:
    gpu_check = load_bench("gpu_check")
    out = tmp_path / "report"
    proc = _run(["--tiny", "--device", "cpu", "--out", str(out), "--shared", str(shared_dir)], timeout=1650)
    report = json.loads((out / "report.json").read_text())
    failed = {s["name"]: s.get("error") for s in report["steps"] if not s["ok"]}
    assert proc.returncode == 0 and not failed, (failed, proc.stdout[-3000:])
    steps = {s["name"]: s for s in report["steps"]}
    assert list(steps) == list(gpu_check.STEPS)
    assert all(isinstance(s["seconds"], float) for s in steps.values())
    assert steps["environment"]["device"] == "cpu" and steps["environment"]["missing_packages"] == []
    assert steps["fixture"]["worst_rel"] <= gpu_check.TOL_FIXTURE
    assert set(steps["vitl_pair"]) >= {"fp32", "tf32", "bf16"}
    assert steps["tuner_update"]["bf16+checkpointing"]["accepted"] == 1
    for name in ("app_multiprocess_full", "app_multiprocess_off", "app_single_process"):
        s = steps[name]
        assert s["exit_code"] == 0 and s["device"] == "cpu" and s["fps"] > 0 and s["memory"], name
    assert steps["app_multiprocess_off"]["tuning_mode"] == "off"
    assert steps["demo_trajectory"]["matched_frames"] >= 3
    assert steps["demo_trajectory"]["ate_difference"] is not None
    md = (out / "report.md").read_text()
    assert "11 of 11 steps passed" in md and "## demo_trajectory" in md


def test_a_failing_step_fails_alone_and_is_reported(tmp_path: Path) -> None:
    out = tmp_path / "report"
    proc = _run(["--tiny", "--device", "cpu", "--out", str(out), "--steps", "app_multiprocess_off"], timeout=300)
    assert proc.returncode == 1, proc.stderr
    report = json.loads((out / "report.json").read_text())
    (step,) = report["steps"]
    assert step["name"] == "app_multiprocess_off" and step["ok"] is False
    assert "app_prepare" in step["error"]
    assert "| app_multiprocess_off | NO |" in (out / "report.md").read_text()


def test_bad_arguments_exit_2(tmp_path: Path, capsys) -> None:
    gpu_check = load_bench("gpu_check")
    assert gpu_check.main(["--out", str(tmp_path / "r"), "--steps", "environment", "bogus"]) == 2
    assert "bogus" in capsys.readouterr().err and not (tmp_path / "r").exists()
    (tmp_path / "file").write_text("")
    assert gpu_check.main(["--out", str(tmp_path / "file")]) == 2
    with pytest.raises(SystemExit) as exc:
        gpu_check.main([])  # --out is required
    assert exc.value.code == 2
