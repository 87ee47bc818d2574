"""The CURVE tcp bus on loopback: the run's keys are admitted, any other client is refused (and logged), and a
message that does not decode is skipped by the receiver instead of raising."""

from __future__ import annotations

import logging
import os
import socket
import stat
import time

import msgpack
import numpy as np
import pytest
import zmq

from ipc.bus_keys import BusKeyError, ClientKeys, load_client_keys, load_key_dir, make_key_dir, run_keys
from ipc.schema import Hello, PromptVersion, encode
from ipc.transport import Broker, BusClient, Endpoints
from tests.ipc.ports import free_pair


def _bus(tmp_path, keys):
    eps = Endpoints.tcp(host="127.0.0.1", port=free_pair(), runtime_dir=tmp_path, curve=keys.local)
    return eps, Broker(eps, server_keys=keys.server)


def _seen(bus: BusClient, seconds: float) -> set[str]:
    out, deadline = set(), time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if isinstance(msg, Hello):
            out.add(msg.run_id)
    return out


def _plaintext_refused(text: str) -> bool:
    """A refusal of a client without CURVE is in the log (libzmq reports it as a protocol error or, depending on
    where the handshake broke off, without detail)."""
    return "does not speak CURVE" in text or "the handshake failed" in text


def test_known_keys_join_and_every_other_client_is_refused(tmp_path, caplog):
    keys = run_keys(tmp_path)
    assert stat.S_IMODE(os.stat(keys.bundle).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(keys.bundle / "client.key_secret").st_mode) == 0o600
    assert not list(keys.bundle.glob("server.key_secret"))  # the server's secret never leaves the app
    caplog.set_level(logging.DEBUG, logger="online3r.bus")
    eps, broker = _bus(tmp_path, keys)
    stranger = ClientKeys(keys.server.public, *zmq.curve_keypair())  # right server, unknown client key
    app = BusClient(eps)
    clients = {"remote": BusClient(eps.__class__(eps.bus_in, eps.bus_out, "", load_client_keys(keys.bundle))),
               "stranger": BusClient(eps.__class__(eps.bus_in, eps.bus_out, "", stranger)),
               "plaintext": BusClient(eps.__class__(eps.bus_in, eps.bus_out, "", None))}
    raw = [socket.create_connection(("127.0.0.1", int(ep.rsplit(":", 1)[1]))) for ep in (eps.bus_in, eps.bus_out)]
    try:
        for s in raw:
            s.sendall(np.random.default_rng(0).bytes(4096))
        deadline = time.monotonic() + 3.0
        seen: set[str] = set()
        while time.monotonic() < deadline and "remote" not in seen:
            for name, c in clients.items():
                c.publish(Hello(run_id=name))
            seen |= _seen(app, 0.1)
        for _ in range(5):  # the refused ones had every chance
            for name, c in clients.items():
                c.publish(Hello(run_id=name))
            app.publish(Hello(run_id="app"))
            seen |= _seen(app, 0.1)
        assert seen - {"app"} == {"remote"}  # the app hears itself, and only the client with the keys
        assert "app" in _seen(clients["remote"], 0.5)
        assert not _seen(clients["stranger"], 0.3) and not _seen(clients["plaintext"], 0.3)
        # the broker's monitor thread logs handshake failures asynchronously: give it time before closing
        deadline = time.monotonic() + 10.0
        while not _plaintext_refused(caplog.text) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        for s in raw:
            s.close()
        for c in [app, *clients.values()]:
            c.close()
        broker.close()
    text = caplog.text
    assert f"unknown CURVE key {stranger.public.decode()}" in text
    assert _plaintext_refused(text), text  # the plaintext client and the raw bytes
    assert "refused" in text and "connection attempt(s) in this run" in text


def test_undecodable_messages_are_skipped_not_raised(tmp_path, caplog):
    keys = run_keys(tmp_path)
    eps, broker = _bus(tmp_path, keys)
    app = BusClient(eps)
    pub = zmq.Context.instance().socket(zmq.PUB)  # an admitted client that sends garbage
    pub.curve_serverkey, pub.curve_publickey, pub.curve_secretkey = keys.server.public, keys.local.public, \
        keys.local.secret
    pub.connect(eps.bus_in)
    good = encode(PromptVersion(version=3, prompt=np.zeros((1, 2, 4), np.float32)))
    head = msgpack.unpackb(bytes(good[1]))

    def tampered(**change):
        return [good[0], msgpack.packb({**head, **change}), *[bytes(f) for f in good[2:]]]

    garbage = [[b"x"], [b"prompt_version|", b"\xc1\xc1"], [b"t|", msgpack.packb([1, 2])],
               tampered(v=999), tampered(t="nope"), tampered(f={"version": "three"}),
               tampered(a=[["prompt", "O", [1, 2, 4]]]), tampered(a=[["prompt", "float32", [-1]]]),
               tampered(a="x"), tampered(f=[1]), tampered(a=[["prompt", "float32", [9, 9, 9]]])]
    try:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:  # until the subscription reached the broker
            pub.send_multipart(encode(Hello(run_id="probe")))
            if "probe" in _seen(app, 0.1):
                break
        _seen(app, 0.2)
        for frames in garbage:
            pub.send_multipart(frames)
        pub.send_multipart(good)
        got = app.recv(3.0)
        assert isinstance(got, PromptVersion) and got.version == 3
        assert app.skipped == len(garbage)
    finally:
        pub.close(linger=0)
        app.close()
        broker.close()
    assert "skipped a message that does not decode" in caplog.text


def test_key_directory_is_made_once_and_checked(tmp_path):
    d = tmp_path / "keys"
    keys, made = load_key_dir(d)
    assert made and stat.S_IMODE(os.stat(d).st_mode) == 0o700
    again, made = load_key_dir(d)
    assert not made and again.server.public == keys.server.public
    assert again.server.allowed[1] == load_client_keys(d / "remote").public
    assert again.local.public != keys.local.public  # the local pair is per run
    os.chmod(d, 0o755)
    with pytest.raises(BusKeyError, match="chmod 700"):
        load_key_dir(d)
    os.chmod(d, 0o700)
    make_key_dir(tmp_path / "other")
    (d / "remote" / "server.key").write_text((tmp_path / "other" / "server.key").read_text())
    with pytest.raises(BusKeyError, match="not this directory's server key"):
        load_key_dir(d)
    with pytest.raises(BusKeyError, match="no such directory"):
        load_client_keys(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BusKeyError, match="server.key_secret"):
        load_key_dir(tmp_path / "empty")
