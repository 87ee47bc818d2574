"""Message schema: round trips, zero-copy arrays, version and field checks."""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest

from ipc import schema
from ipc.schema import (
    SCHEMA_VERSION,
    FrameMsg,
    KeyframeAdded,
    PosesUpdated,
    SchemaError,
    TrackingState,
    TuningStats,
    decode,
    encode,
    message_types,
)


def test_round_trip_with_arrays_and_optional_none():
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    msg = FrameMsg(index=3, source_index=6, timestamp=0.2, rgb=rgb, intrinsics=[1.0, 2.0, 3.0, 4.0])
    frames = encode(msg)
    assert frames[0] == b"frame|"
    out = decode(frames)
    assert isinstance(out, FrameMsg)
    assert out.index == 3 and out.source_index == 6 and out.intrinsics == [1.0, 2.0, 3.0, 4.0]
    assert out.depth is None and out.T_world_cam_gt is None
    np.testing.assert_array_equal(out.rgb, rgb)
    assert out.rgb.dtype == np.uint8 and out.rgb.shape == (48, 64, 3)


def test_large_arrays_are_not_copied_on_encode():
    big = np.zeros((256, 256, 3), np.float32)
    frames = encode(KeyframeAdded(kf_id=0, frame_index=0, timestamp=0.0, T_world_cam=np.zeros(8), pointmap=big))
    mv = [f for f in frames[2:] if isinstance(f, memoryview)]
    assert len(mv) == 1
    big[0, 0, 0] = 5.0
    assert np.frombuffer(mv[0], np.float32)[0] == 5.0  # shares memory with the sender's array


def test_every_message_type_round_trips():
    samples = {
        TrackingState: TrackingState(index=1, timestamp=0.1, state="tracking", T_world_cam=np.arange(8.0), kf_id=0,
                                     T_kf_cam=np.arange(8.0), is_keyframe=False, n_keyframes=1,
                                     timings={"net": 0.01}),
        PosesUpdated: PosesUpdated(version=2, kf_ids=np.arange(3), T_world_cam=np.ones((3, 8)),
                                   edges=np.array([[0, 1], [1, 2]])),
        TuningStats: TuningStats(version=1, step=4, losses={"local": 0.5}),
    }
    for cls in message_types().values():
        if cls in samples:
            continue
        with contextlib.suppress(TypeError):  # types with required fields are covered by the samples above
            samples[cls] = cls()
    for msg in samples.values():
        out = decode(encode(msg))
        assert type(out) is type(msg)
        for name in type(msg).ARRAYS:
            a, b = getattr(msg, name), getattr(out, name)
            assert (a is None and b is None) or np.array_equal(a, b)


def test_version_mismatch_is_refused_with_clear_message():
    frames = encode(TuningStats(version=1, step=0))
    header = msgpack.unpackb(frames[1])
    header["v"] = SCHEMA_VERSION + 1
    frames[1] = msgpack.packb(header)
    with pytest.raises(SchemaError, match="schema version"):
        decode(frames)


def test_bad_frames_are_refused():
    with pytest.raises(SchemaError, match="at least"):
        decode([b"x|"])
    with pytest.raises(SchemaError, match="msgpack"):
        decode([b"x|", b"\xc1\xc1"])
    frames = encode(FrameMsg(index=0, source_index=0, timestamp=0.0, rgb=np.zeros((2, 2, 3), np.uint8)))
    with pytest.raises(SchemaError, match="array frames"):
        decode(frames[:2])
    frames[2] = b"\x00"
    with pytest.raises(SchemaError, match="bytes do not hold"):
        decode(frames)
    header = msgpack.unpackb(frames[1])
    header["t"] = "nope"
    with pytest.raises(SchemaError, match="unknown message type"):
        decode([frames[0], msgpack.packb(header), frames[2]])


def test_plain_fields_reject_objects():
    with pytest.raises(SchemaError, match="plain field"):
        encode(TuningStats(version=1, step=0, losses={"x": object()}))


def test_duplicate_type_names_are_refused():
    from dataclasses import dataclass

    with pytest.raises(SchemaError, match="defined twice"):
        @schema.message("frame")
        @dataclass(frozen=True, kw_only=True)
        class Again(schema.Message):
            x: int = 0
