"""Shared keyframe buffer: growth across chunks, cross-process sharing, the ownership rule, consistency."""

from __future__ import annotations

import multiprocessing as mp
import os
import stat

import numpy as np
import pytest

from ipc.keyframe_buffer import (
    KeyframeBuffer,
    KeyframeBufferError,
    default_buffer_dir,
    default_layout,
    folder_buffer_dir,
)
from ipc.memory import read_status

H, W = 6, 8


def _kf(i: int) -> dict:
    return dict(rgb=np.full((H, W, 3), i, np.uint8), pointmap=np.full((H, W, 3), float(i), np.float32),
                conf=np.full((H, W), 1.0 + i, np.float32), n_fused=1, frame_index=10 * i, timestamp=0.5 * i,
                intrinsics=np.array([1.0, 1.0, 3.0, 2.0]), T_world_cam=np.array([i, 0, 0, 0, 0, 0, 1, 1.0]))


def test_grows_past_chunks_without_cap(tmp_path):
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W), chunk_slots=3)
    for i in range(11):
        assert buf.append(**_kf(i)) == i
    assert len(buf) == 11
    assert len(list(tmp_path.glob("chunk_*.bin"))) == 4
    reader = KeyframeBuffer.attach(tmp_path, role="tuner")
    assert len(reader) == 11
    d = reader.read(10)
    assert d["rgb"][0, 0, 0] == 10 and d["frame_index"] == 100 and d["T_world_cam"][0] == 10
    np.testing.assert_array_equal(reader.poses()[:, 0], np.arange(11))
    reader.close()
    buf.unlink()
    assert not tmp_path.exists()


def test_ownership_rule(tmp_path):
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W))
    buf.append(**_kf(0))
    backend = KeyframeBuffer.attach(tmp_path, role="backend")
    tuner = KeyframeBuffer.attach(tmp_path, role="tuner")
    with pytest.raises(KeyframeBufferError, match="may not write"):
        backend.write(0, pointmap=np.zeros((H, W, 3)))
    with pytest.raises(KeyframeBufferError, match="may not write"):
        buf.write(0, T_world_cam=np.zeros(8))
    with pytest.raises(KeyframeBufferError, match="may not write"):
        tuner.write(0, T_world_cam=np.zeros(8))
    with pytest.raises(KeyframeBufferError, match="only the tracker appends"):
        backend.append(**_kf(1))
    with pytest.raises(KeyframeBufferError, match="does not exist"):
        backend.write(1, T_world_cam=np.zeros(8))
    v0 = buf.version(0, "backend")
    backend.write_poses([0], np.array([[1, 2, 3, 0, 0, 0, 1, 2.0]]))
    assert buf.version(0, "backend") == v0 + 2
    np.testing.assert_array_equal(buf.read(0, "T_world_cam")["T_world_cam"], [1, 2, 3, 0, 0, 0, 1, 2])
    view = tuner.view(0, "pointmap")
    assert not view.flags.writeable
    with pytest.raises(KeyframeBufferError, match="shape"):
        buf.write(0, conf=np.zeros((H + 1, W)))
    with pytest.raises(KeyframeBufferError, match="missing"):
        buf.append(rgb=np.zeros((H, W, 3), np.uint8))
    with pytest.raises(KeyframeBufferError, match="unknown role"):
        KeyframeBuffer.attach(tmp_path, role="boss")
    for b in (backend, tuner, buf):
        b.close()


def test_attach_missing_buffer_says_so(tmp_path):
    with pytest.raises(KeyframeBufferError, match="is the tracker running"):
        KeyframeBuffer.attach(tmp_path, role="backend")


def _child(directory: str, q) -> None:
    buf = KeyframeBuffer.attach(directory, role="backend", timeout_s=10)
    import time
    t0 = time.monotonic()
    while len(buf) < 5 and time.monotonic() - t0 < 10:
        time.sleep(0.005)
    total = float(buf.read(4, "pointmap")["pointmap"].sum())
    buf.write_poses(range(5), np.tile(np.array([0, 0, 0, 0, 0, 0, 1, 3.0]), (5, 1)))
    q.put(total)
    buf.close()


def test_shared_between_processes(tmp_path):
    d = default_buffer_dir()
    try:
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        p = ctx.Process(target=_child, args=(str(d), q))
        p.start()
        buf = KeyframeBuffer.create(d, fields=default_layout(height=H, width=W), chunk_slots=2)
        for i in range(5):
            buf.append(**_kf(i))
        assert q.get(timeout=30) == pytest.approx(4.0 * H * W * 3)
        p.join(30)
        assert p.exitcode == 0
        np.testing.assert_array_equal(buf.poses()[:, 7], 3.0)
        buf.unlink()
    finally:
        import shutil
        shutil.rmtree(d, ignore_errors=True)


def test_run_folder_buffer_is_file_backed_and_reads_back(tmp_path):
    """``runtime.keyframe_buffer: run-folder``: a private folder in the run folder whose memory-mapped files hold
    the keyframes on disk (their pages are page cache, not shared memory: touching 8 MiB of them leaves this
    process's ``RssShmem`` as it was); a keyframe whose pages were handed back to the disk reads back equal."""
    d = folder_buffer_dir(tmp_path)
    assert d.parent == tmp_path and stat.S_IMODE(d.stat().st_mode) == 0o700
    h, w = 96, 128
    buf = KeyframeBuffer.create(d, fields=default_layout(height=h, width=w, depth=True), chunk_slots=8)
    rng = np.random.default_rng(0)
    kfs = [dict(rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                pointmap=rng.normal(size=(h, w, 3)).astype(np.float32), conf=rng.random((h, w), np.float32),
                depth=rng.random((h, w), np.float32), n_fused=i, frame_index=10 * i, timestamp=0.1 * i,
                intrinsics=np.array([100.0, 100.0, 63.5, 47.5]), T_world_cam=np.array([i, 0, 0, 0, 0, 0, 1, 1.0]))
           for i in range(30)]
    shm0 = read_status().get("shared_bytes", 0)
    for kf in kfs:
        buf.append(**kf)
    shm1 = read_status().get("shared_bytes", 0)
    buf.close()
    if shm0 or shm1:  # /proc present: the 8 MiB written are not shared memory
        assert shm1 - shm0 < 2**20
    for f in d.glob("chunk_*.bin"):  # written back and dropped from the page cache
        fd = os.open(f, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
    reader = KeyframeBuffer.attach(d, role="backend")
    assert len(reader) == 30
    for i in (0, 7, 8, 29):  # first and last slots of chunks
        got = reader.read(i)
        for name in ("rgb", "pointmap", "conf", "depth", "T_world_cam"):
            np.testing.assert_array_equal(got[name], kfs[i][name])
    reader.close()
