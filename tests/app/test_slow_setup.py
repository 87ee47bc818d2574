"""A tracker whose set-up on the first frame (loading, compiling the matching kernels) outlasts
``runtime.worker_timeout_s`` is not taken for a hung process: it keeps beating from a helper thread
(``ipc.worker_link.WorkerLink.keep_alive``), and the beats stop after their limit."""

from __future__ import annotations

import time

from ipc.schema import Heartbeat
from ipc.transport import Broker, BusClient, Endpoints, make_runtime_dir
from ipc.worker_link import WorkerLink, WorkerSpec
from tests.app.helpers import run_app, summary, write_config

SETUP_DOUBLES = {"tracker": "tests.app.app_doubles_setup", "backend": "tests.app.app_doubles_setup",
                 "tuner": "tests.app.app_doubles_setup"}


def _beats(app: BusClient, seconds: float) -> list[Heartbeat]:
    got, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        m = app.recv(0.05)
        if isinstance(m, Heartbeat):
            got.append(m)
    return got


def test_keep_alive_beats_while_the_caller_blocks_and_stops_at_its_limit(tmp_path):
    eps = Endpoints.ipc(make_runtime_dir(tmp_path))
    broker, app = Broker(eps), BusClient(eps)
    link = WorkerLink(WorkerSpec(role="tracker", run_id="r", endpoints=eps, heartbeat_s=0.05))
    try:
        deadline = time.monotonic() + 20  # the subscription is live once a beat comes through
        while not _beats(app, 0.1) and time.monotonic() < deadline:
            link.heartbeat(busy="warming", force=True)
        _beats(app, 0.3)
        with link.keep_alive(busy="setting up", limit_s=10.0):
            time.sleep(0.6)  # the caller blocks: no beat of its own
        inside = [b for b in _beats(app, 0.5) if b.busy == "setting up"]
        assert len(inside) >= 5, len(inside)
        assert [b.seq for b in inside] == sorted(b.seq for b in inside)
        with link.keep_alive(busy="hung", limit_s=0.2):
            time.sleep(1.0)
        hung = [b for b in _beats(app, 0.5) if b.busy == "hung"]
        assert 1 <= len(hung) <= 5, len(hung)  # the beats stopped at the limit, long before the call ended
    finally:
        link.bus.close()
        app.close()
        broker.close()


def test_a_first_frame_longer_than_the_worker_timeout_is_not_a_hang(tmp_path, kitchen, capfd):
    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", modules=SETUP_DOUBLES, worker_timeout_s=2.0)
    code = run_app(["--dataset", str(kitchen), "--max-frames", "10", "--predictor", "oracle", "--no-viewer",
                    "--out", str(out), "--config", str(cfg)])
    err = capfd.readouterr().err
    assert code == 0, err
    assert "sent nothing" not in err
    assert summary(out)["frames"] == 10
