"""How much memory this process holds: peak resident memory and its private (anonymous) part.

Read from ``/proc/self/status`` (Linux). Every worker samples it with each heartbeat and reports the peaks in its
``Finished`` summary (``memory``), so a run's ``summary.json`` says per process what it held. The figures:

* ``peak_rss_bytes`` - the kernel's own peak of the resident set (``VmHWM``), shared pages included: pages of the
  shared keyframe buffer that a process has touched count in every process that touched them;
* ``peak_private_bytes`` - the largest private (anonymous: heap, torch tensors) resident memory seen in a sample
  (``RssAnon``); what the process holds on its own, the figure that grows when it keeps copies of keyframe arrays;
* ``shared_bytes`` - shared-memory pages resident in the process at the last sample (``RssShmem``: the keyframe
  buffer, ZeroMQ does not use it).

On systems without ``/proc`` every figure is absent (an empty report).

Returning freed memory: glibc keeps freed heap memory for reuse instead of giving it back, and arrays just above its
mmap threshold (a 128x96 pointmap is 144 KiB) move onto the heap once one such block was freed, where a steady
stream of them fragments it. A tracker that holds 20 MiB of tensors grew by about 140 KiB per frame that way (219
-> 360 MiB private over a 1500-frame run). :class:`MemoryProbe` therefore hands free heap pages back
(``malloc_trim(0)``, :func:`release_free_heap`) at most every ``trim_every_s`` seconds, after the sample, so that the
peaks still show what the process held: measured 3 ms per call in the tracker; with it the tracker stayed within
153-200 MiB over the same run. Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import time
from collections.abc import Callable
from pathlib import Path

_STATUS = Path("/proc/self/status")
_KEYS = {"VmHWM": "peak_rss_bytes", "VmRSS": "rss_bytes", "RssAnon": "private_bytes", "RssShmem": "shared_bytes"}


def read_status(path: Path = _STATUS) -> dict[str, int]:
    """The memory lines of a ``/proc/<pid>/status`` file in bytes (keys of ``_KEYS``' values); ``{}`` without one."""
    try:
        text = path.read_text()
    except OSError:
        return {}
    out: dict[str, int] = {}
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key in _KEYS:
            parts = rest.split()
            if parts and parts[0].isdigit():
                out[_KEYS[key]] = int(parts[0]) * (1024 if len(parts) > 1 and parts[1] == "kB" else 1)
    return out


def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim``, or ``None`` where the C library has none (macOS, musl)."""
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        fn = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


_TRIM = _malloc_trim()


def release_free_heap() -> bool:
    """Give the heap's free pages back to the system (glibc ``malloc_trim(0)``); False where that is not available."""
    if _TRIM is None:
        return False
    _TRIM(0)
    return True


class MemoryProbe:
    """Peaks of this process's memory over the samples taken, and the periodic release of free heap memory (see the
    module docstring)."""

    def __init__(self, path: Path = _STATUS, *, trim_every_s: float | None = 5.0,
                 release: Callable[[], bool] = release_free_heap, clock: Callable[[], float] = time.monotonic) -> None:
        """``trim_every_s``: least seconds between two releases of free heap memory (``None``: never)."""
        self._path = path
        self._peak_private = 0
        self._last: dict[str, int] = {}
        self._trim_every_s = trim_every_s
        self._release, self._clock = release, clock
        self._last_trim = clock()
        self.trims = 0
        """Releases done."""
        self.trim_seconds = 0.0
        """Seconds spent in them."""

    @property
    def last(self) -> dict[str, int]:
        """The figures of the newest sample (keys of ``read_status``; ``{}`` before one or without /proc)."""
        return dict(self._last)

    def sample(self) -> None:
        """Read the current figures and keep the private peak; then release free heap memory when it is due."""
        now = read_status(self._path)
        if now:
            self._last = now
            self._peak_private = max(self._peak_private, now.get("private_bytes", 0))
        self.release_if_due()

    def release_if_due(self) -> None:
        """Release free heap memory if ``trim_every_s`` passed since the last release (no /proc read)."""
        t = self._clock()
        if self._trim_every_s is not None and t - self._last_trim >= self._trim_every_s:
            self._last_trim = t
            if self._release():
                self.trims += 1
                self.trim_seconds += self._clock() - t

    def report(self) -> dict[str, float]:
        """``peak_rss_bytes``, ``peak_private_bytes``, ``shared_bytes`` (after a final sample), ``trims`` and
        ``trim_seconds``; ``{}`` without /proc."""
        self.sample()
        if not self._last:
            return {}
        out: dict[str, float] = {"peak_private_bytes": self._peak_private}
        for key in ("peak_rss_bytes", "shared_bytes"):
            if key in self._last:
                out[key] = self._last[key]
        out["trims"], out["trim_seconds"] = self.trims, round(self.trim_seconds, 4)
        out.update(gpu_peaks())
        return out


def gpu_peaks() -> dict[str, float]:
    """This process's CUDA memory peaks, ``gpu_peak_allocated_bytes`` (``torch.cuda.max_memory_allocated``: tensors)
    and ``gpu_peak_reserved_bytes`` (``torch.cuda.max_memory_reserved``: the caching allocator's pool), summed over
    the visible GPUs; ``{}`` where torch is not loaded or CUDA is not available. No CUDA context is created: a
    process that never used the GPU reports 0."""
    torch = sys.modules.get("torch")
    if torch is None or not torch.cuda.is_available():
        return {}
    n = torch.cuda.device_count()
    return {"gpu_peak_allocated_bytes": float(sum(torch.cuda.max_memory_allocated(i) for i in range(n))),
            "gpu_peak_reserved_bytes": float(sum(torch.cuda.max_memory_reserved(i) for i in range(n)))}
