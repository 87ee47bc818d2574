"""Per-process memory figures (ipc/memory.py): parsing /proc status files and keeping the private peak."""

from __future__ import annotations

import ctypes
import platform
from pathlib import Path

from ipc.memory import MemoryProbe, read_status, release_free_heap

STATUS = """Name:\tpython
VmPeak:\t 2000000 kB
VmHWM:\t  400000 kB
VmRSS:\t  300000 kB
RssAnon:\t  250000 kB
RssFile:\t   40000 kB
RssShmem:\t   10000 kB
Threads:\t4
"""


def test_read_status_gives_bytes(tmp_path: Path) -> None:
    f = tmp_path / "status"
    f.write_text(STATUS)
    got = read_status(f)
    assert got == {"peak_rss_bytes": 400000 * 1024, "rss_bytes": 300000 * 1024, "private_bytes": 250000 * 1024,
                   "shared_bytes": 10000 * 1024}
    assert read_status(tmp_path / "missing") == {}


def test_probe_keeps_the_private_peak_across_samples(tmp_path: Path) -> None:
    f = tmp_path / "status"
    f.write_text(STATUS)
    probe = MemoryProbe(f, trim_every_s=None)
    probe.sample()
    f.write_text(STATUS.replace("RssAnon:\t  250000", "RssAnon:\t  100000").replace("RssShmem:\t   10000",
                                                                                   "RssShmem:\t   20000"))
    rep = probe.report()  # takes a last sample: the peak stays, shared is the last figure
    assert rep == {"peak_private_bytes": 250000 * 1024, "peak_rss_bytes": 400000 * 1024,
                   "shared_bytes": 20000 * 1024, "trims": 0, "trim_seconds": 0.0}
    assert MemoryProbe(tmp_path / "missing").report() == {}


def test_this_process_has_figures() -> None:
    rep = MemoryProbe().report()
    assert rep["peak_rss_bytes"] >= rep["peak_private_bytes"] > 0


def test_free_heap_is_released_at_most_every_trim_every_s(tmp_path: Path) -> None:
    """The release runs after a sample once ``trim_every_s`` passed since the last one, never more often."""
    f = tmp_path / "status"
    f.write_text(STATUS)
    now = [100.0]
    calls: list[float] = []

    def release() -> bool:
        calls.append(now[0])
        return True

    probe = MemoryProbe(f, trim_every_s=5.0, release=release, clock=lambda: now[0])
    for t in (101.0, 104.9, 105.0, 106.0, 109.9, 110.0, 111.0):
        now[0] = t
        probe.sample()
    assert calls == [105.0, 110.0] and probe.trims == 2
    assert MemoryProbe(f, trim_every_s=None, release=release, clock=lambda: 1e9).report()["trims"] == 0
    assert calls == [105.0, 110.0]


def test_release_gives_freed_heap_pages_back() -> None:
    """On glibc, freed small blocks kept on the heap go back to the system: a fragmented 256 MiB of 144 KiB blocks
    (every other one kept) leaves the private memory, after the release, well below what it was with all of them."""
    if platform.libc_ver()[0] != "glibc":
        assert release_free_heap() is False
        return
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD: keep these blocks on the heap, as the dynamic threshold does
    size, n = 147456, 1800
    try:
        blocks = [libc.malloc(size) for _ in range(n)]
        for b in blocks:
            ctypes.memset(b, 1, size)
        full = read_status()["private_bytes"]
        for b in blocks[::2]:
            libc.free(b)
        assert release_free_heap() is True
        after = read_status()["private_bytes"]
        for b in blocks[1::2]:
            libc.free(b)
    finally:
        libc.mallopt(-3, 128 * 1024)
    assert full - after > 0.3 * size * n / 2, (full, after)
