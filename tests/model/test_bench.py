"""bench/model.py: runs, prints its table, and turns bad input into exit code 2 with a one-line message."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "bench" / "model.py"), *args], capture_output=True,
                          text=True, timeout=300, env={"OMP_NUM_THREADS": "1", "PATH": ""})


def test_quick_small_preset_runs():
    out = _run("--quick", "--presets", "test-small", "--sizes", "64x48", "--threads", "1")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert "fwd ms" in lines[1] and lines[-1].startswith("test-small") and "64x48" in lines[-1]


def test_bad_checkpoint_exit_code_2(tmp_path):
    out = _run("--checkpoint", str(tmp_path / "missing.pth"))
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "not found" in out.stderr and "Traceback" not in out.stderr
    bad = tmp_path / "bad.pth"
    bad.write_text("nope")
    out = _run("--checkpoint", str(bad))
    assert out.returncode == 2 and "not a PyTorch checkpoint" in out.stderr


def test_bad_size_exit_code_2():
    out = _run("--sizes", "100x50", "--presets", "test-small")
    assert out.returncode == 2 and "multiples of 16" in out.stderr
