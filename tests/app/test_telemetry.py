"""app/telemetry.py: one line every N tracked frames with the newest memory figures per process and the solves
published since the previous line."""

from __future__ import annotations

import numpy as np

from app.telemetry import Telemetry, allocated_bytes, read_telemetry
from ipc.schema import Heartbeat, PosesUpdated, TrackingState


def _state(i: int, n_kf: int) -> TrackingState:
    return TrackingState(index=i, timestamp=0.1 * i, state="tracking", T_world_cam=np.zeros(8), kf_id=0,
                         T_kf_cam=np.zeros(8), is_keyframe=False, n_keyframes=n_kf)


def _poses(v: int, s: float) -> PosesUpdated:
    return PosesUpdated(version=v, kf_ids=np.arange(2), T_world_cam=np.zeros((2, 8)), solve_seconds=s)


def test_lines_every_n_frames(tmp_path):
    kf = tmp_path / "kf"
    kf.mkdir()
    (kf / "chunk_00000.bin").write_bytes(b"x" * 10000)
    t = Telemetry(tmp_path, every=2, keyframe_dir=kf)
    t.handle(Heartbeat(role="tracker", pid=1, seq=0, private_bytes=100, shared_bytes=7))
    t.handle(_poses(1, 0.5))
    t.handle(_state(0, 1))
    t.handle(Heartbeat(role="backend", pid=2, seq=0, private_bytes=300))
    t.handle(_state(1, 2))  # line 1
    t.handle(Heartbeat(role="tracker", pid=1, seq=1, private_bytes=200, shared_bytes=9))
    t.handle(_poses(2, 1.5))
    t.handle(_poses(3, 2.5))
    t.handle(_state(2, 3))
    t.handle(_state(3, 3))  # line 2
    t.handle(_state(4, 4))
    t.write()  # the end of the input: the last frame's line
    lines = read_telemetry(tmp_path)
    assert [ln["frames"] for ln in lines] == [2, 4, 5] and [ln["keyframes"] for ln in lines] == [2, 3, 4]
    assert [ln["solve_s"] for ln in lines] == [[0.5], [1.5, 2.5], []]
    assert [ln["solves"] for ln in lines] == [1, 3, 3]
    assert lines[0]["private_bytes"]["tracker"] == 100 and lines[1]["private_bytes"]["tracker"] == 200
    assert lines[1]["private_bytes"]["backend"] == 300 and lines[1]["shared_bytes"]["tracker"] == 9
    assert "app" in lines[0]["private_bytes"]
    assert lines[0]["buffer_bytes"] == allocated_bytes(kf) >= 10000
    assert lines[2]["t_s"] >= lines[0]["t_s"] >= 0


def test_off_writes_nothing(tmp_path):
    t = Telemetry(tmp_path, every=0)
    for i in range(5):
        t.handle(_state(i, 1))
    t.write()
    assert not (tmp_path / "telemetry.jsonl").exists() and t.lines == 0
