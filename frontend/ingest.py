"""Ingestion: read frames from a source, resize them to the network size, and feed the tracker's bounded queue.

:class:`Ingestor` is the component (an iterator of ``FrameMsg`` then one ``EndOfStream``); :func:`run_worker` is the
ingestion process loop around it. Replay mode never drops a frame (it blocks while the tracker's queue is full);
live mode (a camera, or ``realtime`` pacing of a file) drops the frame when the queue is full and counts the drops.

Resizing follows MASt3R-SLAM (``research/mast3r_slam.md`` section 2): long side to 512 (rounded), then a centred crop
to multiples of 16 (a square image is cropped to 4:3); 224 mode resizes the short side to 224 and crops a centred
square. Intrinsics are scaled and shifted to match; depth is resized with nearest-neighbour sampling.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from frontend.config import SourceConfig
from frontend.sources import SourceError, open_source
from geometry.camera import Intrinsics
from ipc.config import report
from ipc.schema import (
    BUSY_BLOCKED,
    BUSY_PAUSED,
    BUSY_READING,
    BUSY_WAITING_FOR_END_ACK,
    Control,
    EndOfStream,
    FrameMsg,
    Shutdown,
)
from ipc.transport import FrameSender
from ipc.worker_link import WorkerLink
from model.run_config import valid_image_size

log = logging.getLogger("online3r.ingest")


@dataclass(frozen=True)
class Resize:
    """How one source size maps to the network size: resize to ``resized`` then crop ``crop`` (left, top, w, h)."""

    resized: tuple[int, int]
    """``(width, height)`` after resizing."""
    crop: tuple[int, int, int, int]
    """``(left, top, width, height)`` of the crop in the resized image."""


def plan_resize(width: int, height: int, *, size: int = 512) -> Resize:
    """The resize + crop that turns a ``width x height`` image into network input of ``size``: 512 (long side; any
    other long side of ``model.run_config.valid_image_size`` the same way, e.g. 128 for the bundled demo network),
    224 (square), or 0 (the source size itself, centre-cropped to multiples of the 16-pixel patch; for small inputs
    such as the bundled demo sequence, whose network was trained at that size)."""
    if width < 16 or height < 16:
        raise ValueError(f"image {width}x{height} is too small for the network (needs at least 16x16)")
    if size == 0:
        cw, ch = (width // 16) * 16, (height // 16) * 16
        return Resize((width, height), ((width - cw) // 2, (height - ch) // 2, cw, ch))
    if size == 224:
        scale = 224 / min(width, height)
        w, h = max(224, round(width * scale)), max(224, round(height * scale))
        side = 224
        return Resize((w, h), ((w - side) // 2, (h - side) // 2, side, side))
    if not valid_image_size(size):
        raise ValueError(f"network size must be 512 (or another long side, a multiple of 16), 224 or 0 (native), "
                         f"got {size}")
    s = max(width, height)
    w, h = round(width * size / s), round(height * size / s)
    cx, cy = w // 2, h // 2
    halfw, halfh = ((2 * cx) // 16) * 8, ((2 * cy) // 16) * 8
    if w == h:
        halfh = 3 * halfw // 4
    return Resize((w, h), (cx - halfw, cy - halfh, 2 * halfw, 2 * halfh))


def apply_resize(rgb: np.ndarray, plan: Resize, *, depth: np.ndarray | None = None,
                 intrinsics: Intrinsics | None = None) -> tuple[np.ndarray, np.ndarray | None, Intrinsics | None]:
    """Resize and crop ``rgb`` (``uint8 [H, W, 3]``), ``depth`` (``float32 [H, W]`` m) and ``intrinsics``."""
    h0, w0 = rgb.shape[:2]
    w, h = plan.resized
    interp = cv2.INTER_AREA if w < w0 else cv2.INTER_CUBIC
    out = cv2.resize(rgb, (w, h), interpolation=interp) if (w, h) != (w0, h0) else rgb
    left, top, cw, ch = plan.crop
    out = np.ascontiguousarray(out[top:top + ch, left:left + cw])
    d = None
    if depth is not None:
        d = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST) if (w, h) != (w0, h0) else depth
        d = np.ascontiguousarray(d[top:top + ch, left:left + cw], dtype=np.float32)
    k = None
    if intrinsics is not None:
        k = intrinsics.resized(width=w, height=h).cropped(left=left, top=top, width=cw, height=ch)
    return out, d, k


@dataclass
class IngestStats:
    """Counters of one ingestion run."""

    sent: int = 0
    """Frames handed to the tracker."""
    dropped: int = 0
    """Frames dropped because the tracker's queue was full (live mode)."""
    read_s: float = 0.0
    """Seconds spent reading and decoding."""
    resize_s: float = 0.0
    """Seconds spent resizing."""
    error: str = ""
    """Why the source ended early, if it did."""


class Ingestor:
    """Frames of ``source`` as ``FrameMsg`` (network size), then one ``EndOfStream``.

    ``with_ground_truth`` attaches depth and poses (the oracle predictor needs them; otherwise they are not sent).
    A :class:`~frontend.sources.SourceError` or decoding failure mid-stream ends the stream with
    ``EndOfStream.error`` set, so that the run keeps the frames read so far.
    """

    def __init__(self, source: Any, *, image_size: int = 512, with_ground_truth: bool = False) -> None:
        self.source = source
        self.image_size = image_size
        self.with_ground_truth = with_ground_truth
        self.stats = IngestStats()
        self._plan: Resize | None = None
        self.camera: dict[str, Any] | None = None
        """The source-to-working geometry, set with the first frame: ``source_size`` ``[w, h]``, ``resized``
        ``[w, h]``, ``crop`` ``[left, top, w, h]`` (see :class:`Resize`), ``size`` ``[w, h]`` of the working images
        and ``intrinsics`` ``[fx, fy, cx, cy]`` at the working size (None when the source has none). The app writes
        it into ``summary.json`` (``camera``) so that a run's outputs can be exported without the input."""

    def expected_frames(self) -> int | None:
        """How many frames the source announces (None for a live stream)."""
        try:
            return len(self.source)
        except TypeError:
            return None

    def messages(self) -> Iterator[FrameMsg | EndOfStream]:
        """Yield every frame, then EndOfStream (with ``error`` when the source broke or ended early)."""
        it = iter(self.source)
        index = 0
        expected = self.expected_frames()
        while True:
            t0 = time.perf_counter()
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as exc:  # a reader failing mid-stream ends the stream, the run keeps what it has
                self.stats.error = f"reading the input failed after {index} frame(s): {exc}"
                log.warning("%s", self.stats.error)
                break
            t1 = time.perf_counter()
            if self._plan is None:
                self._plan = plan_resize(rec.width, rec.height, size=self.image_size)
            rgb, depth, k = apply_resize(rec.rgb, self._plan, depth=rec.depth if self.with_ground_truth else None,
                                         intrinsics=rec.intrinsics)
            if self.camera is None:
                self.camera = {"source_size": [rec.width, rec.height], "resized": list(self._plan.resized),
                               "crop": list(self._plan.crop), "size": [rgb.shape[1], rgb.shape[0]],
                               "intrinsics": None if k is None else [k.fx, k.fy, k.cx, k.cy]}
            t2 = time.perf_counter()
            self.stats.read_s += t1 - t0
            self.stats.resize_s += t2 - t1
            gt = rec.T_world_cam if self.with_ground_truth else None
            yield FrameMsg(index=index, source_index=index, timestamp=float(rec.timestamp), rgb=rgb,
                           intrinsics=None if k is None else [k.fx, k.fy, k.cx, k.cy], depth=depth,
                           T_world_cam_gt=gt, t_read=t2)
            index += 1
        skipped = int(getattr(self.source, "skipped", 0) or 0)
        if not self.stats.error and expected is not None and index + skipped < expected:
            self.stats.error = (f"the input ended after {index} of {expected} frames (truncated or corrupt file); "
                                f"the outputs cover the frames read")
            log.warning("%s", self.stats.error)
        yield EndOfStream(n_frames=index, n_dropped=self.stats.dropped, error=self.stats.error)


def open_run_source(src: SourceConfig) -> Any:
    """Open the frame source a run's source section names (``source.dataset`` resolved for ``--demo``)."""
    if src.camera is not None:
        path, kind = f"camera:{src.camera}", "camera"
    elif src.video:
        path, kind = src.video, "video"
    else:
        path, kind = src.dataset, src.dataset_format or "auto"
    return open_source(path, kind=kind, stride=src.stride, max_frames=src.max_frames, calibration=src.calib)


def wants_ground_truth(cfg: Any) -> bool:
    """True when a run (``app.config.RunConfig``) needs the source's depth and poses in its frames: the oracle
    predictor, or the tuner's diagnostic ``tuning.target ground_truth`` (the keyframes' depth)."""
    return cfg.model.predictor == "oracle" or cfg.tuning.target == "ground_truth"


def ingest_report(cfg: Any) -> dict[str, Any]:
    """The sections ingestion reads (``source``, ``model``, ``runtime``) as it tells the app (Ready info)."""
    return report(cfg, "source", "model", "runtime")


def _source_fps(source: Any, default: float) -> float:
    fps = getattr(source, "fps", None)
    return float(fps) if fps else float(default)


def run_worker(spec: Any) -> int:
    """Ingestion process loop: handshake, wait for the app's go (``Control(paused=False)``), stream, exit."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cfg = spec.config
    link = WorkerLink(spec, subscribe=[Control, Shutdown, EndOfStream])
    sender = FrameSender(spec.endpoints.frames, queue_size=cfg.runtime.queue_size)
    live = cfg.source.live
    try:
        source = open_run_source(cfg.source)
    except SourceError as exc:
        link.error(str(exc), bad_input=True)
        link.finish(summary={})
        sender.close(linger_s=0)
        return 2
    ing = Ingestor(source, image_size=int(cfg.model.image_size), with_ground_truth=wants_ground_truth(cfg))
    code = 0
    ack: EndOfStream | None = None
    try:
        if not link.handshake(info={"expected_frames": ing.expected_frames(), "config": ingest_report(cfg)}):
            return 0 if link.stopping else 1
        period = 1.0 / _source_fps(source, cfg.source.fps) if cfg.source.realtime else 0.0
        ack = stream(ing, sender, link, live=live, period_s=period)
    except Exception as exc:
        log.exception("ingestion failed")
        link.error(f"ingestion failed: {type(exc).__name__}: {exc}")
        code = 1
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()
        sender.close(linger_s=0)  # after the tracker's acknowledgement nothing is in flight; else the run stops
        s = ing.stats
        link.finish(summary={"sent": s.sent, "dropped": s.dropped, "read_s": s.read_s, "resize_s": s.resize_s,
                             "error": s.error, "end_acknowledged": ack is not None,
                             "tracker_received": -1 if ack is None else ack.n_received, "pid": os.getpid(),
                             "camera": ing.camera})
    return code


def stream(ing: Ingestor, sender: Any, link: Any, *, live: bool, period_s: float = 0.0) -> EndOfStream | None:
    """Feed every message of ``ing`` into ``sender`` (``ipc.transport.FrameSender``), then wait for the end.

    ``link`` is the process's ``ipc.worker_link.WorkerLink`` subscribed to Control, Shutdown and EndOfStream. The
    stream starts paused (the app's ``Control(paused=False)`` starts it). Replay (``live=False``) blocks while the
    tracker's queue is full, so every frame is delivered; live drops a frame the queue cannot take and counts it.
    ``period_s`` > 0 paces frames (``--realtime``). After the EndOfStream is queued the pipe stays open until the
    tracker forwards the EndOfStream on the bus: that acknowledgement (returned, with ``n_received``) means every
    frame arrived, however slow the tracker is; None when a Shutdown came first. Never closes ``sender``.
    """
    paused = True
    t_start: float | None = None
    for msg in ing.messages():
        while True:  # control: pause / resume / shutdown
            for m in link.poll(timeout_s=0.0 if not paused else 0.02):
                if isinstance(m, Control) and m.paused is not None:
                    paused = m.paused
            link.heartbeat(busy=BUSY_PAUSED if paused else f"{BUSY_READING} (sent {ing.stats.sent} frames)")
            if link.stopping or not paused:
                break
        if link.stopping:
            return None
        if isinstance(msg, FrameMsg) and period_s > 0:
            if t_start is None:
                t_start = time.perf_counter()
            delay = t_start + msg.index * period_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        if isinstance(msg, EndOfStream):
            end = EndOfStream(n_frames=ing.stats.sent, n_dropped=ing.stats.dropped, error=msg.error)
            if not _send_blocking(sender, end, link, sent=ing.stats.sent):
                return None
            return _await_end_ack(link, sent=ing.stats.sent)
        if live:
            if sender.send(_renumber(msg, ing.stats.sent), block=False):
                ing.stats.sent += 1
            else:
                ing.stats.dropped += 1
        elif _send_blocking(sender, _renumber(msg, ing.stats.sent), link, sent=ing.stats.sent):
            ing.stats.sent += 1
        if link.stopping:
            return None
    return None  # messages() always ends with an EndOfStream


def _send_blocking(sender: Any, msg: Any, link: Any, *, sent: int) -> bool:
    """Queue ``msg``, waiting while the tracker's queue is full (heartbeating); False when a Shutdown came."""
    while not sender.send(msg, timeout_s=0.2):
        link.poll(timeout_s=0.0)
        link.heartbeat(busy=f"{BUSY_BLOCKED} (sent {sent} frames)")
        if link.stopping:
            return False
    return True


def _await_end_ack(link: Any, *, sent: int) -> EndOfStream | None:
    """Wait for the tracker's forwarded EndOfStream (heartbeating); None when a Shutdown came first."""
    busy = f"{BUSY_WAITING_FOR_END_ACK} (sent {sent} frames and the end)"
    while not link.stopping:
        for m in link.poll(timeout_s=0.05):
            if isinstance(m, EndOfStream) and m.n_received >= 0:
                if m.n_received != sent:
                    log.error("the tracker received %d of the %d frames sent", m.n_received, sent)
                return m
        link.heartbeat(busy=busy)
    return None


def _renumber(msg: FrameMsg, index: int) -> FrameMsg:
    if msg.index == index:
        return msg
    return FrameMsg(index=index, source_index=msg.source_index, timestamp=msg.timestamp, rgb=msg.rgb,
                    intrinsics=msg.intrinsics, depth=msg.depth, T_world_cam_gt=msg.T_world_cam_gt, t_read=msg.t_read)
