"""One app run with every real worker (tracker, backend, tuner, viewer; oracle predictor) and the matcher's default
``auto`` kernels, in a process of its own whose environment does not set ``ONLINE3R_KERNELS`` (the suite's workers
fork from a fork server that has it set to ``eager``). Single-process, so that inductor compiles the kernels once
for the tracker and the backend (the multiprocess runs' config transport is tests/app/test_config_leaves.py's).

Each worker gets one leaf whose effect shows in that real worker's summary (not in an echo of its config): the
tracker's resolved kernels (``frontend.matching.match_compile``), the backend's graph (``backend.graph.n_consec``)
and the kernels its edge matcher runs (the tracker's matching), the tuner's mode (``tuning.mode``), the viewer's
address (``viewer.port``).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest
import yaml

from app import demo
from frontend.compiled import KERNELS_ENV, compiler_available
from tests.app.helpers import HERE, REPO, summary

N_FRAMES = 6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_real_workers_with_auto_kernels_show_their_config(tmp_path):
    if not compiler_available():
        if os.environ.get("CI"):
            pytest.fail("no C++ compiler on PATH: the default inductor kernels cannot be tested (CI installs g++)")
        pytest.skip("no C++ compiler: inductor cannot compile the default kernels")
    if demo.demo_sequence() is None or demo.demo_checkpoint() is None:
        pytest.skip("the bundled demo sequence or network is not installed")
    port = _free_port()
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({
        "runtime": {"startup_timeout_s": 200.0, "stop_timeout_s": 60.0},
        "frontend": {"matching": {"match_compile": None}},  # refine_compile stays "auto"
        "backend": {"graph": {"n_consec": 2}},
        "tuning": {"mode": "local", "iters_per_keyframe": 1, "backlog": "fifo"},
        "viewer": {"port": port}}))
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != KERNELS_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, "-m", "app.cli", "--demo", "--single-process", "--stride", "5",
                           "--max-frames", str(N_FRAMES), "--config", str(cfg), "--out", str(out)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=380)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "using the eager kernel" not in proc.stderr  # no compilation fell back
    s = summary(out)
    w = s["workers"]
    assert set(w) >= {"tracker", "backend", "tuner", "viewer"}, (sorted(w), proc.stderr[-3000:])
    assert s["frames"] == N_FRAMES and s["predictor"] == "oracle" and s["keyframes"] >= 2
    assert s["ate_rmse"] < max(0.01 * s["trajectory_length"], 0.005)  # the compiled kernels track as eager ones
    # tracker: auto is inductor here (a compiler is on PATH and the variable is unset); match_compile: null is eager
    assert w["tracker"]["kernels"]["refine"] == "inductor" and w["tracker"]["kernels"]["match"] is None
    assert w["tracker"]["kernels"]["seconds"] > 0
    # backend: its edges are matched with the tracker's settings, so with the same kernels
    assert w["backend"]["kernels"] == {k: w["tracker"]["kernels"][k] for k in ("refine", "match")}
    # backend.graph.n_consec: 2: every keyframe after the second has edges to the two before it
    k = w["backend"]["keyframes"]
    assert k == s["keyframes"] and w["backend"]["edges"] - w["backend"]["loop_edges"] == sum(min(i, 2) for i in
                                                                                             range(k))
    # tuner: tuning.mode local (the real tuner's effective mode), one update per keyframe
    assert w["tuner"]["mode"] == "local" and w["tuner"]["steps"] >= 1
    # viewer: it served on the configured port
    assert w["viewer"]["url"].endswith(f":{port}/")
