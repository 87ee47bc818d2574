"""The keyframe buffer checks the free space of /dev/shm at start and falls back to a file-backed folder (with a
warning naming Docker's --shm-size) when a full RAM file system would kill the tracker with SIGBUS."""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from ipc import keyframe_buffer as kb

pytestmark = pytest.mark.skipif(not (os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK)),
                                reason="no writable /dev/shm")


def test_small_shm_falls_back_to_a_file_backed_buffer(monkeypatch, caplog):
    monkeypatch.setattr(kb, "shm_free_bytes", lambda path=kb.SHM_DIR: 64 * 10**6)  # Docker's default
    with caplog.at_level(logging.WARNING, logger="online3r.ipc"):
        path = kb.default_buffer_dir()
    try:
        assert not str(path).startswith("/dev/shm") and path.is_dir()
        assert oct(path.stat().st_mode & 0o777) == "0o700"
        msg = caplog.text
        assert "61 MiB free on /dev/shm" in msg and "file-backed" in msg and "--shm-size" in msg
        buf = kb.KeyframeBuffer.create(path, fields=kb.default_layout(height=6, width=8))  # it works there
        buf.close()
    finally:
        shutil.rmtree(path, ignore_errors=True)


def test_enough_shm_is_used(monkeypatch, caplog):
    monkeypatch.setattr(kb, "shm_free_bytes", lambda path=kb.SHM_DIR: 4 * 2**30)
    with caplog.at_level(logging.WARNING, logger="online3r.ipc"):
        path = kb.default_buffer_dir()
    shutil.rmtree(path, ignore_errors=True)
    assert Path(path).parent == Path("/dev/shm") and not caplog.text


def test_probe_reads_the_file_system():
    free = kb.shm_free_bytes()
    assert free == shutil.disk_usage("/dev/shm").free or abs(free - shutil.disk_usage("/dev/shm").free) < 2**26
    assert np.isfinite(free) and free >= 0
