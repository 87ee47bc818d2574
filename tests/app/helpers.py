"""Helpers of the app tests: build a run config for the test doubles, run the CLI in a subprocess, read outputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
DOUBLES = {"tracker": "tests.app.app_doubles", "backend": "tests.app.app_doubles", "tuner": "tests.app.app_doubles"}


def write_config(path: Path, *, modules: dict | None = None, tuning: str | None = "full", **runtime) -> Path:
    """A YAML run config selecting the test-double worker modules (tuning ``full`` so that the tuner double runs
    with the oracle predictor too, whose default is off; None leaves the mode to its default)."""
    rt = {"worker_modules": DOUBLES if modules is None else modules, "startup_timeout_s": 120.0,
          "stop_timeout_s": 30.0, **runtime}
    data = {"runtime": rt, "model": {"image_size": 224}}
    if tuning is not None:
        data["tuning"] = {"mode": tuning}
    path.write_text(yaml.safe_dump(data))
    return path


def cli(args: list[str], *, env: dict | None = None, timeout: float = 240, **kw) -> subprocess.CompletedProcess:
    """Run ``online3r-app`` (as ``python -m app.cli``) with the doubles importable."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), e.get("PYTHONPATH", "")])
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, env=e, capture_output=True,
                          text=True, timeout=timeout, **kw)


def run_app(args: list[str], *, env: dict | None = None, during=None) -> int:
    """``online3r-app`` in this process (workers are forked from this process's fork server, which has torch
    imported already, so start-up is quick). ``during(out_dir)`` runs in a thread alongside (fault injection)."""
    import threading

    from app.cli import main

    old = {k: os.environ.get(k) for k in (env or {})}
    os.environ.update(env or {})
    th = None
    try:
        if during is not None:
            out = Path(args[args.index("--out") + 1])
            th = threading.Thread(target=during, args=(out,), daemon=True)
            th.start()
        return main(args)
    finally:
        if th is not None:
            th.join(60)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def wait_ready(out: Path, roles: list[str], timeout: float = 150) -> dict[str, int]:
    """pids of ``roles`` once all of them answered the handshake (read from ``out/run.log``)."""
    import re
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        log = (out / "run.log").read_text() if (out / "run.log").exists() else ""
        pids = {m.group(1): int(m.group(2)) for m in re.finditer(r"(\w+) ready \(pid (\d+)\)", log)}
        if all(r in pids for r in roles):
            return pids
        time.sleep(0.05)
    raise AssertionError(f"workers {roles} never became ready")


def summary(out: Path) -> dict:
    """The run's summary.json."""
    return json.loads((out / "summary.json").read_text())


def tum_lines(path: Path) -> list[list[float]]:
    """Non-comment rows of a TUM file."""
    return [[float(x) for x in line.split()] for line in path.read_text().splitlines()
            if line.strip() and not line.startswith("#")]
