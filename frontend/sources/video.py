"""Video-file reader (OpenCV): timestamp = frame number in the file / fps."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2

from frontend.sources.base import FrameSource, RawFrame, SourceError, SourceOptions
from frontend.sources.imageio import to_rgb_uint8

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
"""File extensions (lower case) treated as video files."""

DEFAULT_FPS = 30.0
"""Frame rate assumed when the file does not state one."""


class VideoSource(FrameSource):
    """Frames of a video file, decoded in order (frames outside the selection are grabbed, not decoded)."""

    kind = "video"

    def __init__(self, path: Path, *, options: SourceOptions | None = None) -> None:
        super().__init__(path, options=options)
        if not self.path.is_file():
            raise SourceError(f"video file {self.path} does not exist")
        cap = self._open()
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        cap.release()
        if fps <= 0 or fps > 1000:
            log.warning("%s: no usable frame rate in the file; assuming %.0f fps", self.path, DEFAULT_FPS)
            fps = DEFAULT_FPS
        self.fps = fps
        """Frames per second (timestamps are frame_number / fps)."""
        self.frame_count = n
        """Number of frames the container announces (decoding may end earlier); 0 when it does not say."""
        if n <= 0:
            log.warning("%s: the container does not give a frame count; reading until the stream ends", self.path)
        self._cap: cv2.VideoCapture | None = None
        self._next = 0

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"{self.path}: OpenCV cannot open this video (corrupt file or unsupported codec)")
        return cap

    def _entries(self) -> int | None:
        return self.frame_count if self.frame_count > 0 else None  # None: read in order until the end

    def _read(self, i: int) -> RawFrame | None:
        if self._cap is None or i < self._next:
            self.close()
            self._cap = self._open()
            self._next = 0
        while self._next < i:
            if not self._cap.grab():
                return self._ended(i)
            self._next += 1
        ok, img = self._cap.read()
        self._next += 1
        if not ok or img is None:
            return self._ended(i)
        return RawFrame(timestamp=i / self.fps, rgb=to_rgb_uint8(img), name=f"{self.path.name}#{i}")

    def _ended(self, i: int) -> None:
        if self.frame_count > 0 and i < self.frame_count:
            log.warning("%s: decoding stopped at frame %d of the %d announced", self.path, i, self.frame_count)
        return None

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __iter__(self):
        try:
            got_any = False
            for rec in super().__iter__():
                got_any = True
                yield rec
            if not got_any and (self.frame_count <= 0 or len(self) > 0):
                raise SourceError(f"{self.path}: no frame could be decoded (corrupt file or unsupported codec)")
        finally:
            self.close()
