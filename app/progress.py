"""The console progress bar: frames, frames/s and keyframes (tqdm on a terminal, a log line every 50 frames else)."""

from __future__ import annotations

import logging
import sys
import time

from tqdm import tqdm

from ipc.schema import TrackingState

log = logging.getLogger("online3r.app")


class Progress:
    """Progress of a run, fed with TrackingState messages."""

    def __init__(self, *, total: int | None, live: bool, every: int = 50) -> None:
        self.total = total
        self.live = live
        self.every = every
        self.n = 0
        self.keyframes = 0
        self.t0 = time.perf_counter()
        self._bar = None
        if sys.stderr.isatty():
            self._bar = tqdm(total=total, unit="frame", desc="live" if live else "replay", dynamic_ncols=True)

    def fps(self) -> float:
        """Frames per second since the first update."""
        dt = time.perf_counter() - self.t0
        return self.n / dt if dt > 0 else 0.0

    def update(self, msg: TrackingState) -> None:
        """Count one tracked frame."""
        self.n += 1
        self.keyframes = msg.n_keyframes
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(kf=self.keyframes, fps=f"{self.fps():.1f}", refresh=False)
        elif self.n % self.every == 0:
            tot = f"/{self.total}" if self.total else ""
            log.info("frame %d%s, %d keyframes, %.1f frames/s", self.n, tot, self.keyframes, self.fps())

    def close(self) -> None:
        """Close the bar (idempotent)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
