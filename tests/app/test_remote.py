"""A tuner on "another machine": the app on a tcp:// loopback bus, the tuner joined with python -m app.remote."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from app.remote import endpoints_from
from ipc.transport import TransportError
from tests.app.helpers import HERE, REPO, run_app, summary, write_config


def _free_pair() -> int:
    for _ in range(50):
        with socket.socket() as a:
            a.bind(("127.0.0.1", 0))
            port = a.getsockname()[1]
        with socket.socket() as b:
            try:
                b.bind(("127.0.0.1", port + 1))
                return port
            except OSError:
                continue
    raise RuntimeError("no free port pair")


def test_endpoints_from_address():
    eps = endpoints_from("tcp://10.0.0.2:6000")
    assert eps.bus_in == "tcp://10.0.0.2:6000" and eps.bus_out == "tcp://10.0.0.2:6001"
    with pytest.raises(TransportError):
        endpoints_from("ipc:///tmp/x")


@pytest.mark.slow
def test_remote_tuner_over_tcp_loopback(tmp_path, kitchen, capfd):
    port = _free_pair()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")])
    remote = subprocess.Popen([sys.executable, "-m", "app.remote", "--role", "tuner", "--connect",
                               f"tcp://127.0.0.1:{port}", "--timeout", "200"], cwd=REPO, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out = tmp_path / "out"
        code = run_app(["--dataset", str(kitchen), "--max-frames", "12", "--predictor", "oracle", "--no-viewer",
                        "--out", str(out), "--bus", "tcp", "--bus-port", str(port), "--remote", "tuner",
                        "--config", str(write_config(tmp_path / "c.yaml"))])
        captured = capfd.readouterr()
        assert code == 0, captured.err
        assert "python -m app.remote --role tuner" in captured.out
        s = summary(out)
        assert s["frames"] == 12 and s["failures"] == []
        assert len(s["prompt_versions"]) == s["keyframes"] >= 2  # the remote tuner answered every keyframe
        assert (out / "prompt.safetensors").exists()
        assert s["workers"]["tuner"]["versions"] == s["keyframes"]
        assert remote.wait(60) == 0
    finally:
        if remote.poll() is None:
            remote.kill()
