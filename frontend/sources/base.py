"""The frame-source interface: :class:`FrameRecord`, :class:`FrameSource`, :class:`SourceOptions`, :class:`SourceError`.

Every reader (video, image folder, live camera, TUM RGB-D, 7-Scenes, NRGBD, EuRoC) is a :class:`FrameSource`: an
iterable of :class:`FrameRecord` objects. The base class owns everything the readers share:

* selection of frames by ``start``, ``stride`` and ``max_frames`` (applied to the reader's own frame list);
* skipping unreadable or corrupt frames with a warning, counting them in :attr:`FrameSource.skipped`, and raising
  :class:`SourceError` only when *no* frame at all could be read;
* frames whose size differs from the first frame: resized to the first frame's size (with a warning and a count in
  :attr:`FrameSource.resized`), so that everything downstream sees a single image size;
* the calibration override (``calibration=`` path of a YAML file, see :mod:`frontend.sources.calibration`), and
  undistortion when asked for (``undistort=True``; EuRoC always undistorts).

Timestamps are the dataset's own (TUM: the ``rgb.txt`` value, 7-Scenes: the frame number in the file name, image
folders: the position in sorted order, videos: ``frame_number / fps``), so that a trajectory written with them can be
scored against the dataset's ground truth without renumbering.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geometry.camera import Intrinsics

log = logging.getLogger(__name__)


class SourceError(ValueError):
    """Bad input to a frame source: the message says what is wrong and what to do."""


@dataclass(frozen=True)
class FrameRecord:
    """One frame delivered by a :class:`FrameSource`."""

    index: int
    """0-based position of this frame in the delivered stream (after start / stride / skipped frames)."""
    timestamp: float
    """The dataset's own timestamp, in the dataset's units (seconds for TUM and video, frame number for 7-Scenes)."""
    rgb: np.ndarray
    """Colour image, ``uint8 [H, W, 3]`` RGB."""
    depth: np.ndarray | None = None
    """Depth, ``float32 [H, W]`` metres along the camera z axis, ``0`` = invalid; ``None`` when the source has none."""
    T_world_cam: np.ndarray | None = None
    """Ground-truth camera-to-world pose, ``float64 [4, 4]`` (OpenCV camera axes); ``None`` when unknown."""
    intrinsics: Intrinsics | None = None
    """Pinhole intrinsics of ``rgb`` (after any undistortion / resizing); ``None`` when unknown."""
    name: str = ""
    """The frame's file name (or ``"frame N"``), for messages."""

    def __post_init__(self) -> None:
        if self.rgb.dtype != np.uint8 or self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise SourceError(f"{self.name}: rgb must be uint8 [H, W, 3], got {self.rgb.dtype} {self.rgb.shape}")
        if self.depth is not None and (self.depth.dtype != np.float32 or self.depth.shape != self.rgb.shape[:2]):
            raise SourceError(f"{self.name}: depth must be float32 {self.rgb.shape[:2]}, got "
                              f"{self.depth.dtype} {self.depth.shape}")
        if self.T_world_cam is not None and self.T_world_cam.shape != (4, 4):
            raise SourceError(f"{self.name}: T_world_cam must be [4, 4], got {self.T_world_cam.shape}")

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return int(self.rgb.shape[1])


@dataclass(frozen=True)
class SourceOptions:
    """Options every frame source understands."""

    start: int = 0
    """Index into the reader's frame list of the first frame to deliver."""
    stride: int = 1
    """Deliver every ``stride``-th frame of the reader's list, starting at ``start``."""
    max_frames: int | None = None
    """Stop after delivering this many frames (``None``: no limit)."""
    calibration: Path | None = None
    """YAML file with ``fx, fy, cx, cy[, distortion][, width, height]`` that overrides the source's intrinsics."""
    undistort: bool = False
    """Undistort images (and depth) with the intrinsics' distortion; the delivered intrinsics then have none."""

    def __post_init__(self) -> None:
        if not isinstance(self.start, int) or self.start < 0:
            raise SourceError(f"start must be an integer >= 0, got {self.start!r}")
        if not isinstance(self.stride, int) or self.stride < 1:
            raise SourceError(f"stride must be an integer >= 1, got {self.stride!r}")
        if self.max_frames is not None and (not isinstance(self.max_frames, int) or self.max_frames < 1):
            raise SourceError(f"max_frames must be an integer >= 1 or None, got {self.max_frames!r}")


@dataclass
class RawFrame:
    """What a reader returns for one entry of its frame list, before the shared processing of the base class."""

    timestamp: float
    """The dataset's timestamp of this frame."""
    rgb: np.ndarray
    """Colour image ``uint8 [H, W, 3]`` RGB (use :func:`frontend.sources.imageio.to_rgb_uint8`)."""
    depth: np.ndarray | None = None
    """Depth ``float32 [H, W]`` metres, 0 = invalid, or None."""
    T_world_cam: np.ndarray | None = None
    """Ground-truth pose ``float64 [4, 4]`` or None."""
    name: str = ""
    """File name for messages."""


class FrameUnreadable(Exception):
    """Raised by a reader's :meth:`FrameSource._read` for one frame that cannot be read (skipped with a warning)."""


@dataclass
class _Undistorter:
    map_x: np.ndarray
    map_y: np.ndarray
    intrinsics: Intrinsics


class FrameSource:
    """Base class of all frame readers: iterate to get :class:`FrameRecord` objects.

    Subclasses implement :meth:`_entries` (the number of frames, or ``None`` for an unbounded live stream) and
    :meth:`_read` (one frame by its position in the reader's list), and set :attr:`native_intrinsics` (or leave it
    ``None``). Iteration is restartable for file-based sources.
    """

    kind: str = "base"
    """Short name of the format (``tum``, ``7scenes``, ``video``, ...)."""

    def __init__(self, path: Path, *, options: SourceOptions | None = None) -> None:
        self.path = Path(path)
        self.options = options or SourceOptions()
        self.native_intrinsics: Intrinsics | None = None
        """Intrinsics the dataset itself provides (before calibration override and undistortion)."""
        self.skipped: int = 0
        """Number of frames skipped because they could not be read (updated during iteration)."""
        self.resized: int = 0
        """Number of frames resized to the first frame's size (updated during iteration)."""
        self._calibration = None
        if self.options.calibration is not None:
            from frontend.sources.calibration import load_calibration  # lazy: import cycle (calibration imports base)

            self._calibration = load_calibration(self.options.calibration)
        self._undistorter: _Undistorter | None = None

    # ----- to implement -------------------------------------------------------------------------------------------
    def _entries(self) -> int | None:
        """Number of frames in the reader's list (``None``: unbounded live stream)."""
        raise NotImplementedError

    def _read(self, i: int) -> RawFrame | None:
        """Read frame ``i`` of the reader's list; raise :class:`FrameUnreadable` to skip it; ``None`` ends a stream."""
        raise NotImplementedError

    def close(self) -> None:
        """Release any open device or file (no-op by default)."""

    # ----- shared behaviour ---------------------------------------------------------------------------------------
    def selected_positions(self) -> range | None:
        """Positions in the reader's list that iteration visits (``None`` for a live stream)."""
        n = self._entries()
        if n is None:
            return None
        o = self.options
        r = range(o.start, n, o.stride)
        if o.max_frames is not None:
            r = r[: o.max_frames]
        return r

    def __len__(self) -> int:
        """Upper bound of the number of frames delivered (unreadable frames are skipped); live streams raise."""
        r = self.selected_positions()
        if r is None:
            raise TypeError(f"{self.kind} source has no length (live stream)")
        return len(r)

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def has_intrinsics(self) -> bool:
        """True when frames come with intrinsics (the dataset's own or a calibration file's)."""
        return self.native_intrinsics is not None or self._calibration is not None

    def intrinsics_for(self, width: int, height: int) -> Intrinsics | None:
        """Intrinsics of the delivered images of size ``width x height``: calibration override, else native."""
        base = self.native_intrinsics
        if self._calibration is not None:
            base = self._calibration.intrinsics(width=width, height=height, source=str(self.options.calibration))
        if base is None:
            return None
        if (base.width, base.height) != (width, height):
            if abs(base.width / base.height - width / height) > 0.01:
                raise SourceError(f"{self.path}: intrinsics are for {base.width}x{base.height} but the images are "
                                  f"{width}x{height} (another aspect ratio); pass a calibration file for this size")
            log.warning("%s: intrinsics are for %dx%d, images are %dx%d; scaling the intrinsics", self.path,
                        base.width, base.height, width, height)
            base = base.resized(width=width, height=height)
        return base

    def __iter__(self) -> Iterator[FrameRecord]:
        self.skipped = 0
        self.resized = 0
        positions = self.selected_positions()
        o = self.options
        delivered = 0
        size: tuple[int, int] | None = None
        intr: Intrinsics | None = None
        live = positions is None
        pos_iter = iter(positions) if positions is not None else itertools.count()
        for pos in pos_iter:
            if o.max_frames is not None and delivered >= o.max_frames:
                break
            try:
                raw = self._read(pos)
            except FrameUnreadable as e:
                self.skipped += 1
                log.warning("%s: skipping unreadable frame %d: %s", self.path, pos, e)
                continue
            if raw is None:
                break
            if live and (pos < o.start or (pos - o.start) % o.stride):
                continue  # live streams are read in order; frames outside the selection are dropped
            rgb, depth = raw.rgb, raw.depth
            h, w = rgb.shape[:2]
            if size is None:
                size = (w, h)
                intr = self.intrinsics_for(w, h)
                if o.undistort and intr is not None and intr.has_distortion:
                    self._undistorter = _make_undistorter(intr)
                    intr = self._undistorter.intrinsics
            elif (w, h) != size:
                self.resized += 1
                log.warning("%s: frame %s is %dx%d, the first frame was %dx%d; resizing it", self.path,
                            raw.name or pos, w, h, size[0], size[1])
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if w > size[0] else cv2.INTER_LINEAR)
                if depth is not None:
                    depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            if self._undistorter is not None:
                u = self._undistorter
                rgb = cv2.remap(rgb, u.map_x, u.map_y, cv2.INTER_LINEAR)
                if depth is not None:
                    depth = cv2.remap(depth, u.map_x, u.map_y, cv2.INTER_NEAREST)
            yield FrameRecord(index=delivered, timestamp=float(raw.timestamp), rgb=np.ascontiguousarray(rgb),
                              depth=None if depth is None else np.ascontiguousarray(depth, dtype=np.float32),
                              T_world_cam=None if raw.T_world_cam is None else np.asarray(raw.T_world_cam, np.float64),
                              intrinsics=intr, name=raw.name or f"frame {pos}")
            delivered += 1
        if self.skipped:
            log.warning("%s: %d unreadable frame(s) skipped, %d delivered", self.path, self.skipped, delivered)
        if delivered == 0 and self.skipped > 0:
            raise SourceError(f"{self.path}: none of the {self.skipped} selected frames could be read "
                              "(corrupt or unsupported files); check the files or the path")

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The dataset's full ground-truth trajectory ``(timestamps [N] float64, T_world_cam [N, 4, 4] float64)``.

        Timestamps are in the same units as :attr:`FrameRecord.timestamp`. ``None`` when the source has none.
        """
        return None


def _make_undistorter(intr: Intrinsics) -> _Undistorter:
    """Undistortion maps to a pinhole camera: alpha 0 (no black borders), principal point centred (as MASt3R-SLAM)."""
    K = intr.K()
    dist = np.asarray(intr.distortion, dtype=np.float64)
    size = (intr.width, intr.height)
    K_new, _ = cv2.getOptimalNewCameraMatrix(K, dist, size, 0, size, centerPrincipalPoint=True)
    map_x, map_y = cv2.initUndistortRectifyMap(K, dist, None, K_new, size, cv2.CV_32FC1)
    return _Undistorter(map_x, map_y, Intrinsics.from_K(K_new, width=intr.width, height=intr.height))


def sort_by_timestamp(timestamps: list[float], items: list, *, what: str) -> tuple[list[float], list]:
    """Sort ``items`` by ``timestamps`` when the file lists them out of order, and drop repeated timestamps.

    Both cases log a warning naming ``what`` (the file). Returns the sorted timestamps and items.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if len(ts) > 1 and np.any(np.diff(ts) <= 0):
        order = np.argsort(ts, kind="stable")
        n_back = int(np.sum(np.diff(ts) < 0))
        keep = [int(order[0])]
        for k in order[1:]:
            if ts[k] != ts[keep[-1]]:
                keep.append(int(k))
        n_dup = len(ts) - len(keep)
        log.warning("%s: timestamps are not increasing (%d step(s) backwards, %d repeated); frames are delivered "
                    "in timestamp order and repeats dropped", what, n_back, n_dup)
        return [float(ts[k]) for k in keep], [items[k] for k in keep]
    return [float(t) for t in ts], list(items)


FORMATS = ("tum", "7scenes", "nrgbd", "euroc", "video", "folder", "camera")
"""Format names accepted by :func:`open_source` (besides ``"auto"``)."""


def open_source(path: str | Path, *, kind: str = "auto", start: int = 0, stride: int = 1,
                max_frames: int | None = None, calibration: str | Path | None = None,
                undistort: bool = False) -> FrameSource:
    """Open a frame source; the format is detected from ``path`` unless ``kind`` names it.

    ``path`` is a video file (``.mp4 .avi .mkv .mov ...``), an image folder, a TUM RGB-D sequence folder (has
    ``rgb.txt``), a 7-Scenes scene or ``seq-XX`` folder, an NRGBD scene (``images/`` + ``poses.txt``), a EuRoC
    sequence (``mav0/``), or a live camera written ``camera:N`` / ``webcam`` / a bare integer ``N``.
    ``kind`` is one of :data:`FORMATS` or ``"auto"``. ``start``, ``stride`` and ``max_frames`` select frames;
    ``calibration`` is a YAML file (see :mod:`frontend.sources.calibration`) that overrides the intrinsics;
    ``undistort`` remaps images to a distortion-free pinhole camera (EuRoC always does). Raises :class:`SourceError`
    for a missing path, an unknown format or an empty source.
    """
    from frontend.sources.detect import detect_format, make_source  # lazy: import cycle (detect imports base)

    options = SourceOptions(start=start, stride=stride, max_frames=max_frames,
                            calibration=None if calibration is None else Path(calibration), undistort=undistort)
    if calibration is not None and not Path(calibration).is_file():
        raise SourceError(f"calibration file {calibration} does not exist; pass an existing YAML file")
    text = str(path)
    if kind == "auto":
        kind = detect_format(text)
    elif kind not in FORMATS:
        raise SourceError(f"unknown source format {kind!r}; use one of auto, {', '.join(FORMATS)}")
    return make_source(kind, text, options=options)


__all__ = ["FORMATS", "FrameRecord", "FrameSource", "FrameUnreadable", "RawFrame", "SourceError", "SourceOptions",
           "open_source", "sort_by_timestamp"]
