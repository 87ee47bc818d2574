"""The end of a replay is lossless, however slow the tracker: a consumer at 1 s per frame behind a queue of 2
receives every one of 30 frames and the EndOfStream (with the 5 s socket linger this replaced, 28 of 30 came), and
ingestion closes its end of the pipe only after the tracker's acknowledgement."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from frontend.ingest import Ingestor, stream
from ipc.schema import Control, EndOfStream, FrameMsg
from ipc.transport import Broker, BusClient, Endpoints, FrameReceiver, FrameSender, make_runtime_dir
from ipc.worker_link import WorkerLink, WorkerSpec

N_FRAMES = 30
DELAY_S = 1.0
QUEUE = 2


class _Source:
    """N small frames with depth and pose (a replay: it has a length)."""

    skipped = 0

    def __len__(self):
        return N_FRAMES

    def __iter__(self):
        from frontend.sources import FrameRecord

        for i in range(N_FRAMES):
            yield FrameRecord(index=i, timestamp=i / 30, rgb=np.full((32, 32, 3), i, np.uint8),
                              depth=np.ones((32, 32), np.float32), T_world_cam=np.eye(4))


@pytest.mark.slow
def test_slow_consumer_gets_every_frame_and_the_end(tmp_path):
    eps = Endpoints.ipc(make_runtime_dir(tmp_path))
    broker = Broker(eps)
    spec = WorkerSpec(role="ingest", run_id="t", endpoints=eps, heartbeat_s=0.2)
    result: dict = {}

    def ingestion():  # what frontend.ingest.run_worker does around stream(), in a thread of its own
        link = WorkerLink(spec, subscribe=[Control, EndOfStream])
        sender = FrameSender(eps.frames, queue_size=QUEUE)
        ing = Ingestor(_Source(), image_size=0, with_ground_truth=True)
        try:
            result["ack"] = stream(ing, sender, link, live=False)
            result["sent"] = ing.stats.sent
        finally:
            result["closed_at"] = time.monotonic()
            sender.close(linger_s=0)
            link.close()

    rx = FrameReceiver(eps.frames, queue_size=QUEUE)
    bus = BusClient(eps)
    th = threading.Thread(target=ingestion, daemon=True)
    th.start()
    got: list[int] = []
    end = None
    try:
        deadline = time.monotonic() + N_FRAMES * DELAY_S + 60
        while end is None and time.monotonic() < deadline:
            if not got:
                bus.publish(Control(paused=False))  # repeated until the subscription has reached the broker
            msg = rx.recv(timeout_s=0.1)
            if isinstance(msg, FrameMsg):
                got.append(msg.index)
                time.sleep(DELAY_S)  # the slow tracker
            elif isinstance(msg, EndOfStream):
                end = msg
                assert th.is_alive() and "closed_at" not in result  # still waiting for the acknowledgement
                bus.publish(dataclasses.replace(msg, n_received=len(got)))  # what TrackerNode forwards
        th.join(10)
    finally:
        rx.close()
        bus.close()
        broker.close()
    assert got == list(range(N_FRAMES))
    assert end is not None and end.n_frames == N_FRAMES and end.error == ""
    assert result["sent"] == N_FRAMES and result["ack"] is not None and result["ack"].n_received == N_FRAMES
