"""Live camera reader (OpenCV ``VideoCapture`` on a device index); timestamp = seconds since the stream opened."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2

from frontend.sources.base import FrameSource, RawFrame, SourceError, SourceOptions
from frontend.sources.imageio import to_rgb_uint8

log = logging.getLogger(__name__)

MAX_CONSECUTIVE_FAILURES = 30
"""The stream ends after this many failed reads in a row (camera unplugged)."""


def _opencv_capture(index: int) -> Any:
    return cv2.VideoCapture(index)


class CameraSource(FrameSource):
    """A live camera. Unbounded (``len()`` raises); ``start``/``stride`` drop frames as they arrive.

    ``capture_factory(index)`` returns an object with ``isOpened()``, ``read() -> (ok, bgr)`` and ``release()``
    (``cv2.VideoCapture`` by default; tests pass a fake). ``clock`` returns seconds (``time.monotonic``).
    """

    kind = "camera"

    def __init__(self, index: int, *, options: SourceOptions | None = None,
                 capture_factory: Callable[[int], Any] = _opencv_capture,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(Path(f"camera:{index}"), options=options)
        self.index = int(index)
        self._factory = capture_factory
        self._clock = clock
        self._cap: Any = None
        self._t0 = 0.0
        cap = self._factory(self.index)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise SourceError(f"camera {index} cannot be opened; check that it is connected and not in use")
        self._cap = cap

    def _entries(self) -> None:
        return None

    def _read(self, i: int) -> RawFrame | None:
        if self._cap is None:
            self._cap = self._factory(self.index)
            if not self._cap.isOpened():
                raise SourceError(f"camera {self.index} cannot be reopened")
        if i == 0:
            self._t0 = self._clock()
        for _ in range(MAX_CONSECUTIVE_FAILURES):
            ok, img = self._cap.read()
            if ok and img is not None:
                try:
                    rgb = to_rgb_uint8(img)
                except ValueError as e:
                    log.warning("camera %d: dropping a frame: %s", self.index, e)
                    continue
                return RawFrame(timestamp=self._clock() - self._t0, rgb=rgb, name=f"camera {self.index} #{i}")
        log.warning("camera %d: %d failed reads in a row; ending the stream", self.index, MAX_CONSECUTIVE_FAILURES)
        return None

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
