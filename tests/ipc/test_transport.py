"""Transport: runtime dir permissions, bus broker over ipc:// and tcp:// loopback, frame pipe bounds."""

from __future__ import annotations

import socket
import stat
import time

import numpy as np
import pytest

from ipc.schema import Control, FrameMsg, Heartbeat, TuningStats
from ipc.transport import (
    Broker,
    BusClient,
    Endpoints,
    FrameReceiver,
    FrameSender,
    TransportError,
    make_runtime_dir,
    wait_for,
)


def _free_port_pair() -> int:
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port < 65000:
            with socket.socket() as s2:
                try:
                    s2.bind(("127.0.0.1", port + 1))
                except OSError:
                    continue
            return port
    raise RuntimeError("no free port pair")


def test_runtime_dir_is_private(tmp_path):
    d = make_runtime_dir(tmp_path)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700


def _exchange(eps: Endpoints) -> None:
    broker = Broker(eps)
    a = BusClient(eps, subscribe=[TuningStats])
    b = BusClient(eps, subscribe=[Control])
    try:
        # slow-joiner: publish until the subscription has propagated
        got = None
        deadline = time.monotonic() + 5
        while got is None and time.monotonic() < deadline:
            b.publish(TuningStats(version=1, step=7, losses={"l": 1.0}))
            got = a.recv(0.05)
        assert isinstance(got, TuningStats) and got.step == 7
        a.publish(Heartbeat(role="x", pid=1, seq=0))  # nobody subscribed: must not reach b's filter
        a.publish(Control(paused=True))
        msg = wait_for(b, [Control, Heartbeat], timeout_s=5)
        assert isinstance(msg, Control) and msg.paused is True
    finally:
        a.close()
        b.close()
        broker.close()


def test_bus_over_ipc(tmp_path):
    _exchange(Endpoints.ipc(make_runtime_dir(tmp_path)))


def test_bus_over_tcp_loopback(tmp_path):
    _exchange(Endpoints.tcp(host="127.0.0.1", port=_free_port_pair(), runtime_dir=make_runtime_dir(tmp_path)))


def test_port_in_use_raises_transport_error(tmp_path):
    port = _free_port_pair()
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", port))
    blocker.listen(1)
    try:
        with pytest.raises(TransportError, match="already in use"):
            Broker(Endpoints.tcp(port=port, runtime_dir=make_runtime_dir(tmp_path)))
    finally:
        blocker.close()


def test_bad_port_is_refused(tmp_path):
    with pytest.raises(TransportError, match="out of range"):
        Endpoints.tcp(port=70000, runtime_dir=tmp_path)


def test_frame_pipe_is_bounded_and_ordered(tmp_path):
    eps = Endpoints.ipc(make_runtime_dir(tmp_path))
    rx = FrameReceiver(eps.frames, queue_size=2)
    tx = FrameSender(eps.frames, queue_size=2)
    big = np.zeros((256, 256, 3), np.uint8)  # above the kernel-buffer size is not needed; HWM counts messages
    sent = 0
    for i in range(200):
        if not tx.send(FrameMsg(index=i, source_index=i, timestamp=float(i), rgb=big), block=False):
            break
        sent += 1
    assert 2 <= sent < 200, sent  # the queue filled up: live mode would drop here
    got = []
    while True:
        m = rx.recv(0.5)
        if m is None:
            break
        got.append(m.index)
    assert got == list(range(sent))
    tx.close()
    rx.close()
