"""A device the machine lacks is refused before any worker starts (exit 2, one line naming it, no traceback), and a
run in which a worker died never exits 0."""

from __future__ import annotations

import time

import pytest

from ipc import fake_cuda
from tests.app.helpers import run_app, summary, write_config

DYING = {"tracker": "tests.app.dying_doubles", "backend": "tests.app.dying_doubles",
         "tuner": "tests.app.dying_doubles"}


@pytest.fixture
def one_fake_gpu():
    fake_cuda.install()
    yield
    fake_cuda.uninstall()


def _refused(tmp_path, capsys, device: str) -> str:
    out = tmp_path / "out"
    t0 = time.monotonic()
    code = run_app(["--demo", "--device", device, "--no-viewer", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert time.monotonic() - t0 < 30  # imports only (seconds; generous for a loaded CI machine)
    assert not out.exists(), "refused before the run started: no output folder"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_refused(tmp_path, capsys):
    line = _refused(tmp_path, capsys, "cuda")
    assert line.startswith("online3r-app: error: --device cuda: CUDA is not available on this machine (torch ")
    assert "use --device cpu or auto" in line


def test_unknown_device_is_refused(tmp_path, capsys):
    assert "--device tpu: not a torch device" in _refused(tmp_path, capsys, "tpu")


def test_absent_gpu_index_is_refused(tmp_path, capsys, one_fake_gpu):
    line = _refused(tmp_path, capsys, "cuda:3")
    assert "--device cuda:3: this machine has 1 CUDA device(s) (cuda:0 to cuda:0)" in line


def test_backend_dying_while_draining_fails_the_run(tmp_path, kitchen, capfd):
    """The backend raises after the input ended (EndOfStream came first): the run used to exit 0."""
    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", modules=DYING)
    code = run_app(["--dataset", str(kitchen), "--max-frames", "6", "--predictor", "oracle", "--no-viewer",
                    "--out", str(out), "--config", str(cfg)])
    err = capfd.readouterr().err
    assert code == 1, err
    s = summary(out)
    assert s["exit_code"] == 1 and "backend" in s["end_reason"], s["end_reason"]
    assert s["frames"] == 6
