"""Periodic figures of a running multiprocess run: ``telemetry.jsonl`` in the output folder.

With ``output.telemetry_every`` = N > 0 the app appends one JSON line every N tracked frames (and one at the end of
the input), so that a long run's growth can be followed while it runs (``bench/long_run.py`` reads it):

* ``frames``, ``keyframes``, ``t_s`` - tracked frames and keyframes so far, seconds since the first tracked frame;
* ``solves``, ``solve_s`` - backend solves so far, and the wall seconds of every solve published since the previous
  line (``PosesUpdated.solve_seconds``);
* ``private_bytes`` - per process, its private (anonymous) resident memory: each worker's from its newest
  ``Heartbeat``, the app's own read when the line is written (``ipc.memory``);
* ``shared_bytes`` - per worker, the shared-memory pages it has resident (``RssShmem``; the keyframe buffer's pages
  are counted in every process that touched them, so they are not summed);
* ``buffer_bytes`` - the bytes the keyframe buffer's files hold (allocated blocks, counted once: on ``/dev/shm`` they
  are RAM that is no process's private memory).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from ipc.memory import read_status
from ipc.schema import Heartbeat, PosesUpdated, TrackingState

FILE_NAME = "telemetry.jsonl"


def allocated_bytes(directory: str | Path | None) -> int:
    """Bytes the files directly in ``directory`` occupy (``st_blocks``: sparse holes are free); 0 without it."""
    if directory is None:
        return 0
    total = 0
    try:
        with os.scandir(directory) as it:
            for e in it:
                if e.is_file(follow_symlinks=False):
                    total += e.stat(follow_symlinks=False).st_blocks * 512
    except OSError:
        return total
    return total


class Telemetry:
    """Writes ``telemetry.jsonl`` (see the module docstring); fed with every bus message the app receives."""

    def __init__(self, out_dir: str | Path, *, every: int, keyframe_dir: str | Path | None = None) -> None:
        self.every = int(every)
        self.path = Path(out_dir) / FILE_NAME
        self.keyframe_dir = keyframe_dir
        self.frames = 0
        self.keyframes = 0
        self.solves = 0
        self._solve_s: list[float] = []
        self._private: dict[str, int] = {}
        self._shared: dict[str, int] = {}
        self._t0: float | None = None
        self.lines = 0
        """Lines written."""
        if self.every > 0:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text("")

    def handle(self, msg: Any) -> None:
        """Take the figures of one message; write a line every ``every`` tracked frames."""
        if self.every <= 0:
            return
        if isinstance(msg, Heartbeat):
            if msg.private_bytes:
                self._private[msg.role] = int(msg.private_bytes)
                self._shared[msg.role] = int(msg.shared_bytes)
        elif isinstance(msg, PosesUpdated):
            self.solves += 1
            self._solve_s.append(round(float(msg.solve_seconds), 5))
        elif isinstance(msg, TrackingState):
            if self._t0 is None:
                self._t0 = time.perf_counter()
            self.frames += 1
            self.keyframes = int(msg.n_keyframes)
            if self.frames % self.every == 0:
                self.write()

    def write(self) -> None:
        """Append one line with the figures as they are now."""
        if self.every <= 0:
            return
        app = read_status().get("private_bytes", 0)
        line = {"frames": self.frames, "keyframes": self.keyframes,
                "t_s": round(time.perf_counter() - self._t0, 3) if self._t0 is not None else 0.0,
                "solves": self.solves, "solve_s": self._solve_s,
                "private_bytes": {"app": app, **self._private}, "shared_bytes": dict(self._shared),
                "buffer_bytes": allocated_bytes(self.keyframe_dir)}
        self._solve_s = []
        with self.path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        self.lines += 1


def read_telemetry(path: str | Path) -> list[dict[str, Any]]:
    """The lines of a ``telemetry.jsonl`` file (or of the one in a run folder), in order."""
    p = Path(path)
    if p.is_dir():
        p = p / FILE_NAME
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
