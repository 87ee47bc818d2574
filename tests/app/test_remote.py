"""A tuner on "another machine": the app on a tcp:// loopback bus, the tuner joined with python -m app.remote."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app.remote import endpoints_from, main
from ipc.bus_keys import make_key_dir, run_keys
from ipc.schema import Hello
from ipc.transport import Broker, BusClient, Endpoints, TransportError
from tests.app.helpers import HERE, REPO, run_app, summary, write_config
from tests.ipc.ports import free_pair


def test_endpoints_from_address():
    eps = endpoints_from("tcp://10.0.0.2:6000")
    assert eps.bus_in == "tcp://10.0.0.2:6000" and eps.bus_out == "tcp://10.0.0.2:6001"
    with pytest.raises(TransportError):
        endpoints_from("ipc:///tmp/x")


def _bundle(out: Path, timeout: float = 120) -> Path:
    """The remote workers' key bundle of the run writing ``out`` (from its log)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = (out / "run.log").read_text() if (out / "run.log").exists() else ""
        m = re.search(r"remote workers' keys in (\S+)", text)
        if m:
            return Path(m.group(1))
        time.sleep(0.05)
    raise AssertionError("the app never said where the bus keys are")


@pytest.mark.slow
def test_remote_tuner_over_tcp_loopback(tmp_path, kitchen, capfd):
    """The remote tuner connects with the per-run keys (copied from the folder the app printed) and its prompt
    versions reach the tracker over the CURVE bus."""
    port = free_pair()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")])
    remote: dict[str, subprocess.Popen] = {}

    def join(out: Path) -> None:
        keys = shutil.copytree(_bundle(out), tmp_path / "bus-keys")  # what scp -r does on the other machine
        remote["p"] = subprocess.Popen([sys.executable, "-m", "app.remote", "--role", "tuner", "--connect",
                                        f"tcp://127.0.0.1:{port}", "--keys", str(keys), "--timeout", "200"],
                                       cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    try:
        out = tmp_path / "out"
        code = run_app(["--dataset", str(kitchen), "--max-frames", "12", "--predictor", "oracle", "--no-viewer",
                        "--out", str(out), "--bus", "tcp", "--bus-port", str(port), "--remote", "tuner",
                        "--config", str(write_config(tmp_path / "c.yaml"))], during=join)
        captured = capfd.readouterr()
        assert code == 0, captured.err
        assert "python -m app.remote --role tuner" in captured.out and "--keys ./bus-keys" in captured.out
        assert "scp -r " in captured.out
        s = summary(out)
        assert s["frames"] == 12 and s["failures"] == []
        assert len(s["prompt_versions"]) == s["keyframes"] >= 2  # the remote tuner answered every keyframe
        assert (out / "prompt.safetensors").exists()
        assert s["workers"]["tuner"]["versions"] == s["keyframes"]
        assert s["workers"]["tracker"]["prompt_version"] >= 1  # the tracker switched to the remote's prompts
        assert remote["p"].wait(60) == 0
    finally:
        if "p" in remote and remote["p"].poll() is None:
            remote["p"].kill()


def test_remote_without_or_with_wrong_keys_is_refused(tmp_path, capfd):
    """The remote side: no keys, or keys of another run, get no Hello (the app refuses them) and exit 2 saying
    why; a missing key folder is exit 2 at once."""
    keys = run_keys(tmp_path)
    eps = Endpoints.tcp(host="127.0.0.1", port=free_pair(), runtime_dir=tmp_path, curve=keys.local)
    broker = Broker(eps, server_keys=keys.server)
    app = BusClient(eps)
    stop = threading.Event()

    def hello() -> None:
        while not stop.is_set():
            app.publish(Hello(run_id="r", config={"x": 1}))
            time.sleep(0.05)

    th = threading.Thread(target=hello, daemon=True)
    th.start()
    try:
        other = make_key_dir(tmp_path / "other") / "remote"
        for extra in ([], ["--keys", str(other)]):
            assert main(["--role", "tuner", "--connect", eps.bus_in, "--timeout", "1.5", *extra]) == 2
        assert main(["--role", "tuner", "--connect", eps.bus_in, "--keys", str(tmp_path / "nope")]) == 2
    finally:
        stop.set()
        th.join(5)
        app.close()
        broker.close()
    err = capfd.readouterr().err
    assert "refuses clients without its keys: pass the copy it printed with --keys DIR" in err
    assert "or it refused these keys" in err and "no such directory" in err
