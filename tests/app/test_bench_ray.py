"""``online3r-bench --ray``: the in-domain table (the bundled demo sequence, 40 frames, single-process runs, tuning
``off`` and ``full``) run sequentially and as Ray tasks on a local Ray instance gives the same rows; failed runs and
dead workers are retried once and then reported as failed rows; Ctrl-C cancels the outstanding tasks; without Ray,
``--ray`` says how to install it.

Faults are injected through the test-only hook ``app.executors.FAULT_ENV``: the variable names a folder, set before
the module's one Ray instance starts (its workers inherit it); a file ``SEQUENCE.MODE`` there lists what the job's
next attempts do (``raise``: the run raises; ``crash``: the worker process dies), one line per attempt.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from app.bench import main
from app.executors import FAULT_ENV, RAY_INSTALL, RayExecutor

FRAMES = 40


@pytest.fixture(scope="module")
def ray_local(tmp_path_factory):
    """One local Ray instance for the module (started as ``--ray local`` starts it; the tables' ``--ray local``
    runs use it and leave it running), with the fault hook's folder in its environment."""
    if importlib.util.find_spec("ray") is None:
        if os.environ.get("CI"):
            pytest.fail("Ray is not installed: CI installs the cluster extra")
        pytest.skip(f"Ray is not installed ({RAY_INSTALL})")
    faults = tmp_path_factory.mktemp("faults")
    old = os.environ.get(FAULT_ENV)
    os.environ[FAULT_ENV] = str(faults)
    ex = RayExecutor("local", single_process=True)
    try:
        yield SimpleNamespace(faults=faults, ray=ex.ray)
    finally:
        ex.close()
        if old is None:
            os.environ.pop(FAULT_ENV, None)
        else:
            os.environ[FAULT_ENV] = old


def _args(tmp_path: Path, out: Path, *, modes: tuple[str, ...] = ("off", "full"), frames: int = FRAMES) -> list[str]:
    """The in-domain table on the demo sequence (the suite's other sequences are not rendered: only the demo is
    asked for), with a fixed tuning schedule (the adaptive one depends on timing) and one tracker thread."""
    cfg = tmp_path / "bench.yaml"
    cfg.write_text(yaml.safe_dump({"tuning": {"schedule": "fixed", "iters_per_keyframe": 1},
                                   "runtime": {"tracker_threads": 1}}))
    root = tmp_path / "indomain"
    root.mkdir(exist_ok=True)
    return ["indomain", str(root), "--sequences", "demo", "--single-process", "--max-frames", str(frames),
            "--config", str(cfg), "--out", str(out), "--modes", *modes]


def _results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def _wait_idle(ray, cpus: float = 2.0, timeout: float = 120.0) -> None:
    """Until every CPU of the local instance is free again (the next test's tasks start at once)."""
    t0 = time.monotonic()
    while ray.available_resources().get("CPU", 0) < cpus:
        assert time.monotonic() - t0 < timeout, ray.available_resources()
        time.sleep(0.5)


def test_without_ray_the_flag_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "out"
    assert main([*_args(tmp_path, out), "--ray", "local"]) == 2
    err = capsys.readouterr().err
    assert RAY_INSTALL in err and "Traceback" not in err
    assert not out.exists()  # refused before anything ran
    # the resource flags belong to --ray
    assert main([*_args(tmp_path, out), "--ray-cpus-per-task", "2"]) == 2
    assert "--ray-cpus-per-task" in capsys.readouterr().err


def test_an_address_without_a_cluster_is_bad_input(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "out"
    for address in ("127.0.0.1:1", "ray://127.0.0.1:1", "nowhere"):  # nothing listens on port 1; no port
        assert main([*_args(tmp_path, out), "--ray", address]) == 2, address
        err = capsys.readouterr().err
        assert f"--ray {address}:" in err and "Traceback" not in err, err
    assert not (out / "results.json").exists()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_sequential_and_ray_tables_agree_and_a_failed_run_is_retried(tmp_path, ray_local):
    seq, par = tmp_path / "seq", tmp_path / "ray"
    assert main(_args(tmp_path, seq)) == 0
    marker = ray_local.faults / "demo.full"
    marker.write_text("raise\n")  # the full run's first attempt fails
    assert main([*_args(tmp_path, par), "--ray", "local"]) == 0
    assert marker.read_text().split() == []  # the hook fired
    a, b = _results(seq), _results(par)
    assert a["executor"] == "sequential" and "ray" not in a
    assert b["executor"] == "ray" and b["ray"]["address"] == "local" and b["ray"]["cpus_per_task"] == 1.0
    assert b["ray"]["gpus_per_task"] == 0.0 and b["ray"]["nodes"] == [socket.gethostname()]
    assert [(r["sequence"], r["mode"]) for r in a["rows"]] == [("demo", "off"), ("demo", "full")]
    assert [(r["sequence"], r["mode"]) for r in b["rows"]] == [("demo", "off"), ("demo", "full")]
    for ra, rb in zip(a["rows"], b["rows"], strict=True):
        assert ra["exit_code"] == rb["exit_code"] == 0 and ra["frames"] == rb["frames"] == FRAMES
        assert abs(ra["ate_rmse"] - rb["ate_rmse"]) <= 1e-6, (ra["mode"], ra["ate_rmse"], rb["ate_rmse"])
        for key in ("keyframes", "lost_frames", "tuning_steps", "accuracy", "completion"):
            assert ra.get(key) == pytest.approx(rb.get(key), abs=1e-6), key
        assert ra["node"] == rb["node"] == socket.gethostname()  # one machine: this one
        assert "node_id" not in ra and len(rb["node_id"]) > 20  # the Ray node's id
        assert ra["attempts"] == 1
        assert "_prompt" not in ra and "_prompt" not in rb  # the prompt travels to `second` only
    assert [r["attempts"] for r in b["rows"]] == [1, 2]  # full: failed once, run again, succeeded
    assert b["rows"][1]["tuning_steps"] > 0  # the full rows did tune (the table compares two different modes)
    full = json.loads((par / "demo" / "full" / "summary.json").read_text())
    assert full["config"]["runtime"]["tracker_threads"] == 1  # the config's, not the task's CPUs
    md = (par / "results.md").read_text()
    assert "| demo | off |" in md and "| demo | full |" in md and "failed" not in md
    _wait_idle(ray_local.ray)


@pytest.mark.slow
def test_failing_twice_and_dead_workers_give_failed_rows_and_the_table_ends(tmp_path, ray_local, capsys):
    f = ray_local.faults
    (f / "demo.off").write_text("raise\nraise\n")  # fails both attempts
    (f / "demo.full").write_text("crash\nraise\nraise\n")  # its worker dies; Ray runs the task again; fails twice
    out = tmp_path / "out"
    assert main([*_args(tmp_path, out, modes=("off", "full", "second")), "--ray", "local"]) == 1
    rows = _results(out)["rows"]
    assert [r["mode"] for r in rows] == ["off", "full", "second"]
    assert all(r["exit_code"] == 1 and r["attempts"] == 2 for r in rows), rows
    assert "injected fault" in rows[0]["error"] and "injected fault" in rows[1]["error"]
    assert "saved no prompt" in rows[2]["error"]  # second waited for full's row
    assert (f / "demo.full").read_text().split() == []  # the crash was retried by Ray, then both attempts raised
    md = (out / "results.md").read_text()
    assert "| demo | off | failed (exit 1) |" in md and "| demo | full, 2nd pass | failed (exit 1) |" in md
    # a task whose worker dies on both of Ray's tries is a failed row, and the rows that need it too
    (f / "demo.full").write_text("crash\ncrash\n")
    out2 = tmp_path / "out2"
    assert main([*_args(tmp_path, out2, modes=("full", "second")), "--ray", "local"]) == 1
    rows = _results(out2)["rows"]
    assert [r["mode"] for r in rows] == ["full", "second"] and all(r["exit_code"] == 1 for r in rows)
    assert "Worker" in rows[0]["error"] or "died" in rows[0]["error"], rows[0]
    assert "attempts" not in rows[0]  # no row came back from the task
    assert (out2 / "results.md").read_text().count("failed (exit 1)") == 2
    assert "Traceback" not in capsys.readouterr().out
    _wait_idle(ray_local.ray)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ctrl_c_cancels_the_outstanding_tasks(tmp_path, ray_local):
    (ray_local.faults / "demo.off").write_text("raise\nraise\n")  # a row that finishes at once
    out = tmp_path / "out"
    sent = threading.Event()

    def interrupt() -> None:  # Ctrl-C once the first row is in, while the full run is going
        t0 = time.monotonic()
        while time.monotonic() - t0 < 300:
            if (out / "results.json").is_file() and _results(out)["rows"]:
                time.sleep(1.0)
                sent.set()
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.2)

    th = threading.Thread(target=interrupt, daemon=True)
    th.start()
    t0 = time.monotonic()
    code = main([*_args(tmp_path, out, frames=150), "--ray", "local"])
    th.join(10)
    assert sent.is_set() and code == 130
    assert [(r["mode"], r["exit_code"]) for r in _results(out)["rows"]] == [("off", 1)]  # the finished row
    _wait_idle(ray_local.ray, timeout=60)  # the cancelled run stopped: its CPU is free again
    summary = out / "demo" / "full" / "summary.json"
    if summary.is_file():  # the app's own end of an interrupted run
        assert json.loads(summary.read_text())["frames"] < 150
    assert time.monotonic() - t0 < 240


LOOPBACK_HEX = {"0100007F", "00000000000000000000000001000000", "0000000000000000FFFF00000100007F"}
"""127.0.0.1 and ::1 / ::ffff:127.0.0.1 as ``/proc/net/tcp*`` write them (little-endian words)."""


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads Linux's /proc/net/tcp")
def test_the_local_instance_listens_on_the_loopback_interface_only(ray_local):
    """``--ray local`` serves nothing beyond this machine: the node's address is 127.0.0.1 and every socket its
    servers listen on is a loopback one (Ray's default is every interface; catches a dropped loopback_only)."""
    ray = ray_local.ray
    assert [n["NodeManagerAddress"] for n in ray.nodes() if n.get("Alive")] == ["127.0.0.1"]
    ports = set()
    for n in ray.nodes():
        ports |= {int(n[k]) for k in ("NodeManagerPort", "ObjectManagerPort") if n.get(k)}
    gcs = ray.get_runtime_context().gcs_address
    ports.add(int(gcs.rsplit(":", 1)[1]))
    by_port: dict[int, set[str]] = {}
    for name in ("tcp", "tcp6"):
        for line in (Path("/proc/net") / name).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            if state == "0A":
                addr, port = local.rsplit(":", 1)
                by_port.setdefault(int(port, 16), set()).add(addr)
    assert ports and ports <= set(by_port), (ports, sorted(by_port))
    for port in ports:
        assert by_port[port] <= LOOPBACK_HEX, (port, by_port[port])
