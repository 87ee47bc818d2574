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
"""

from __future__ import annotations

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


class MemoryProbe:
    """Peaks of this process's memory over the samples taken (see the module docstring)."""

    def __init__(self, path: Path = _STATUS) -> None:
        self._path = path
        self._peak_private = 0
        self._last: dict[str, int] = {}

    def sample(self) -> None:
        """Read the current figures and keep the private peak."""
        now = read_status(self._path)
        if now:
            self._last = now
            self._peak_private = max(self._peak_private, now.get("private_bytes", 0))

    def report(self) -> dict[str, int]:
        """``peak_rss_bytes``, ``peak_private_bytes``, ``shared_bytes`` (after a final sample); ``{}`` without /proc."""
        self.sample()
        if not self._last:
            return {}
        out = {"peak_private_bytes": self._peak_private}
        for key in ("peak_rss_bytes", "shared_bytes"):
            if key in self._last:
                out[key] = self._last[key]
        return out
