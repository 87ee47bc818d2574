"""The GPU path without a GPU: the app with the bundled demo network, tuning full and the backend, on the fake CUDA
device (``ipc.fake_cuda``: CPU tensors that say cuda:0 and raise where CUDA would), single-process and multiprocess
(each worker installs the device: the app passes it in the worker spec). What a real GPU would refuse (a CUDA
tensor meeting a CPU tensor, a CUDA tensor converted to numpy) fails these runs."""

from __future__ import annotations

import pytest

from app import demo
from ipc import fake_cuda
from tests.app.helpers import cli, run_app, summary

FRAMES = 20
ITERS = 2  # tuner iterations per keyframe: every stage runs, quickly


def _args(out, *extra):
    ck = demo.demo_checkpoint()
    if ck is None or demo.demo_sequence() is None:
        pytest.skip("the bundled demo network or sequence is not installed")
    return ["--demo", "--checkpoint", str(ck), "--tuning", "full", "--device", "cuda", "--max-frames",
            str(FRAMES), "--no-viewer", "--out", str(out), "--tuning.iters_per_keyframe", str(ITERS), *extra]


def _check(s):
    assert s["device"] == "cuda" and s["predictor"] == "network" and s["tuning_mode"] == "full"
    assert s["frames"] == FRAMES and s["keyframes"] >= 2
    assert "backend" in s["roles"] and "tuner" in s["roles"]


@pytest.mark.timeout(900)
def test_single_process_demo_on_fake_cuda(tmp_path, capfd):
    out = tmp_path / "out"
    fake_cuda.install()
    try:
        code = run_app(_args(out, "--single-process"))
        syncs = fake_cuda.CALLS["synchronize"]
    finally:
        fake_cuda.uninstall()
    err = capfd.readouterr().err
    assert code == 0, err
    s = summary(out)
    _check(s)
    assert syncs >= 2 * FRAMES  # the tracker's stage timers synchronise around the network on CUDA
    assert "gpu_peak_allocated_bytes" in s["memory"]["app"] and "gpu_peak_reserved_bytes" in s["memory"]["app"]
    assert s["worker_info"]["backend"]["device"] == "cuda"


@pytest.mark.timeout(900)
def test_multiprocess_app_on_fake_cuda(tmp_path):
    out = tmp_path / "out"
    res = cli(_args(out), env={fake_cuda.ENV: "1", "ONLINE3R_KERNELS": "eager"}, timeout=850)
    assert res.returncode == 0, res.stderr[-3000:]
    s = summary(out)
    _check(s)
    for role in ("tracker", "backend", "tuner"):
        assert "gpu_peak_allocated_bytes" in s["memory"][role], (role, s["memory"][role])
    assert s["worker_info"]["tracker"]["device"] == "cuda"
