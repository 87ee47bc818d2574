"""Per-process memory figures (ipc/memory.py): parsing /proc status files and keeping the private peak."""

from __future__ import annotations

from pathlib import Path

from ipc.memory import MemoryProbe, read_status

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
    probe = MemoryProbe(f)
    probe.sample()
    f.write_text(STATUS.replace("RssAnon:\t  250000", "RssAnon:\t  100000").replace("RssShmem:\t   10000",
                                                                                   "RssShmem:\t   20000"))
    rep = probe.report()  # takes a last sample: the peak stays, shared is the last figure
    assert rep == {"peak_private_bytes": 250000 * 1024, "peak_rss_bytes": 400000 * 1024,
                   "shared_bytes": 20000 * 1024}
    assert MemoryProbe(tmp_path / "missing").report() == {}


def test_this_process_has_figures() -> None:
    rep = MemoryProbe().report()
    assert rep["peak_rss_bytes"] >= rep["peak_private_bytes"] > 0
