"""The one keyframe reader (ipc/keyframe_reader.py): the buffer for local processes, messages for remote ones, one
error type with a message that says what is missing and why; zero-copy views of many slots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ipc.keyframe_buffer import KeyframeBuffer, default_layout
from ipc.keyframe_reader import KeyframeReader, KeyframeUnavailable
from ipc.schema import KeyframeAdded

H, W = 4, 6


def _append(buf: KeyframeBuffer, k: int) -> None:
    buf.append(rgb=np.full((H, W, 3), k, np.uint8), pointmap=np.full((H, W, 3), float(k), np.float32),
               conf=np.full((H, W), 1.0 + k, np.float32), n_fused=1, frame_index=k, timestamp=0.1 * k,
               intrinsics=np.zeros(4), T_world_cam=np.eye(1, 8, 6)[0])


def _msg(k: int, *, arrays: bool) -> KeyframeAdded:
    a = dict(rgb=np.full((H, W, 3), 99, np.uint8), pointmap=np.full((H, W, 3), 99.0, np.float32),
             conf=np.full((H, W), 99.0, np.float32)) if arrays else {}
    return KeyframeAdded(kf_id=k, frame_index=k, timestamp=0.1 * k, T_world_cam=np.eye(1, 8, 6)[0], **a)


def test_a_local_process_reads_the_buffer_and_ignores_message_arrays(tmp_path: Path) -> None:
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W), chunk_slots=2)
    for k in range(3):
        _append(buf, k)
    reader = KeyframeReader(tmp_path, role="tuner")
    got = reader.read(1, "rgb", "pointmap", msg=_msg(1, arrays=True))
    assert int(got["rgb"][0, 0, 0]) == 1 and float(got["pointmap"].mean()) == 1.0
    view = reader.view(2, "conf")
    # slots 0-1 share a chunk: one zero-copy view; 0-2 span two chunks: None
    two = reader.slots("pointmap", 2)
    assert two.shape == (2, H, W, 3) and not view.flags.writeable and not two.flags.writeable
    buf.write(2, conf=np.full((H, W), 7.0, np.float32))
    buf.write(1, pointmap=np.full((H, W, 3), 5.0, np.float32))
    assert float(view.mean()) == 7.0 and float(two[1].mean()) == 5.0 and float(two[0].mean()) == 0.0  # no copies
    assert reader.slots("pointmap", 3) is None
    assert reader.has("rgb") and not reader.has("depth")
    with pytest.raises(KeyframeUnavailable, match="keyframe 3 is not in the shared keyframe buffer .it holds 3."):
        reader.read(3, "rgb")
    reader.close()
    buf.close()


def test_a_remote_process_reads_the_message(tmp_path: Path) -> None:
    reader = KeyframeReader(None, role="viewer")
    assert not reader.shared and not reader.has("rgb")
    got = reader.read(0, "pointmap", "conf", msg=_msg(0, arrays=True))
    assert float(got["pointmap"].mean()) == 99.0 and got["conf"].shape == (H, W)
    with pytest.raises(KeyframeUnavailable, match=r"keyframe 0: the message carries no \['rgb'\] and this process "
                                                  "has no shared buffer"):
        reader.read(0, "rgb", msg=_msg(0, arrays=False))
    with pytest.raises(KeyframeUnavailable, match="no shared keyframe buffer"):
        reader.view(0, "rgb")


def test_no_buffer_in_time_is_unavailable(tmp_path: Path) -> None:
    reader = KeyframeReader(tmp_path / "never", role="backend", attach_timeout_s=0.05)
    with pytest.raises(KeyframeUnavailable, match="is the tracker running"):
        reader.read(0, "rgb")


def test_the_default_chunk_holds_a_long_run(tmp_path: Path) -> None:
    """At 512x384 a chunk holds at least 32 keyframes, at the demo's 128x96 over 900 (zero-copy solves)."""
    from ipc.keyframe_buffer import chunk_slots_for

    assert chunk_slots_for(default_layout(height=384, width=512)) >= 32
    assert chunk_slots_for(default_layout(height=96, width=128, depth=True)) >= 900
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W, depth=True))
    assert buf.chunk_slots == chunk_slots_for(default_layout(height=H, width=W, depth=True))
    buf.close()
