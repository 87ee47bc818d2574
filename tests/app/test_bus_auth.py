"""The app's tcp bus security: refused beyond loopback without keys (exit 2, before anything is bound), CURVE keys
per run on loopback, ``--bus-insecure`` said at start, and a run on a CURVE bus that intruders (wrong keys, no keys,
random bytes, garbage from a client with the keys) cannot stop or steer. All traffic stays on 127.0.0.1."""

from __future__ import annotations

import re
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from app.bus import is_loopback, open_bus
from app.cli import build_parser, config_from_args, main
from ipc.bus_keys import ClientKeys, load_client_keys
from ipc.schema import PromptVersion, Shutdown, encode
from ipc.transport import BusClient, Endpoints
from tests.app.helpers import run_app, summary, write_config
from tests.ipc.ports import free_pair


def _cfg(*argv):
    return config_from_args(build_parser().parse_args(["--demo", *argv]))


@pytest.mark.parametrize("extra", [["--bus-host", "0.0.0.0"], ["--bus-host", "192.168.7.7"],
                                   ["--bus-host", "*"], ["--bus-keys", "k", "--bus-insecure"]])
def test_tcp_bus_beyond_loopback_without_keys_is_exit_2(tmp_path, kitchen, capsys, extra):
    out = tmp_path / "o"
    code = main(["--dataset", str(kitchen), "--predictor", "oracle", "--no-viewer", "--out", str(out),
                 "--bus", "tcp", *extra, "--config", str(write_config(tmp_path / "c.yaml"))])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    if "--bus-insecure" in extra:
        assert "contradict" in err
    else:
        assert "needs keys: add --bus-keys run" in err and "--bus-insecure" in err
    assert not out.exists()  # refused before the output folder, the port probe and the broker


def test_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("127.1.2.3") and is_loopback("::1") and is_loopback("localhost")
    assert not any(is_loopback(h) for h in ("0.0.0.0", "*", "10.0.0.2", "myhost", "::"))


def test_open_bus_per_run_keys_and_insecure(tmp_path, capsys):
    eps, keys = open_bus(_cfg("--bus", "tcp", "--bus-port", "6000"), tmp_path)
    printed = capsys.readouterr().out
    assert keys is not None and eps.curve == keys.local and keys.bundle == tmp_path / "bus-keys"
    assert f":{tmp_path / 'bus-keys'} ./bus-keys" in printed and "scp -r " in printed
    assert load_client_keys(keys.bundle).public in keys.server.allowed
    assert keys.local.public in keys.server.allowed
    eps, keys = open_bus(_cfg("--bus", "tcp", "--bus-insecure"), tmp_path / "x")
    assert keys is None and eps.curve is None
    assert "neither encrypted nor authenticated (--bus-insecure)" in capsys.readouterr().err
    eps, keys = open_bus(_cfg("--bus-keys", "run"), tmp_path)  # ipc: as always
    assert keys is None and eps.bus_in.startswith("ipc://")


def _intruders(port: int, stop: threading.Event, out: Path) -> None:
    """Until ``stop``: a client with unknown keys and a plaintext one publish Shutdown and a PromptVersion, raw
    sockets send random bytes, and a client with the run's keys sends frames that are no message."""
    rng = np.random.default_rng(1)
    deadline = time.monotonic() + 120
    bundle = None
    while bundle is None and time.monotonic() < deadline and not stop.is_set():
        text = (out / "run.log").read_text() if (out / "run.log").exists() else ""
        m = re.search(r"remote workers' keys in (\S+)", text)
        bundle = Path(m.group(1)) if m else None
        time.sleep(0.05)
    if bundle is None:
        return
    right = load_client_keys(bundle)
    base = Endpoints(f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}", "")
    wrong = ClientKeys(right.server_public, *zmq.curve_keypair())
    bad = [BusClient(Endpoints(base.bus_in, base.bus_out, "", k)) for k in (wrong, None)]
    garbage = zmq.Context.instance().socket(zmq.PUB)
    garbage.curve_serverkey, garbage.curve_publickey, garbage.curve_secretkey = right.server_public, right.public, \
        right.secret
    garbage.connect(base.bus_in)
    evil = PromptVersion(version=777, prompt=np.zeros((1, 1, 4), np.float32))
    try:
        while not stop.is_set():
            for c in bad:
                c.publish(Shutdown(reason="intruder", drain=False))
                c.publish(evil)
            frames = encode(evil)
            garbage.send_multipart([frames[0], rng.bytes(64)])
            garbage.send_multipart([b"shutdown|", b"\x81\xa1v\x03"])
            for p in (port, port + 1):
                try:
                    with socket.create_connection(("127.0.0.1", p), timeout=1) as s:
                        s.sendall(rng.bytes(512))
                except OSError:
                    pass
            time.sleep(0.1)
    finally:
        garbage.close(linger=0)
        for c in bad:
            c.close()


@pytest.mark.slow
def test_run_on_a_curve_bus_ignores_intruders(tmp_path, kitchen):
    port = free_pair()
    out = tmp_path / "out"
    stop = threading.Event()
    th = threading.Thread(target=_intruders, args=(port, stop, out), daemon=True)
    th.start()
    try:
        code = run_app(["--dataset", str(kitchen), "--max-frames", "12", "--predictor", "oracle", "--no-viewer",
                        "--out", str(out), "--bus", "tcp", "--bus-port", str(port),
                        "--config", str(write_config(tmp_path / "c.yaml"))])
    finally:
        stop.set()
        th.join(10)
    assert code == 0
    s = summary(out)
    assert s["frames"] == 12 and s["failures"] == []
    assert 777 not in [v["version"] for v in s["prompt_versions"]]  # no foreign prompt reached the tracker
    assert len(s["prompt_versions"]) == s["workers"]["tuner"]["versions"]
    assert 1 <= s["workers"]["tracker"]["prompt_version"] < 777
    log = (out / "run.log").read_text()
    assert "CURVE (encrypted; only this run's keys admitted)" in log
    assert "refused a client with an unknown CURVE key" in log
    assert "does not speak CURVE" in log
    assert "skipped a message that does not decode" in log
    assert "connection attempt(s) in this run" in log
