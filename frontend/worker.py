"""The tracker process: frames from the frame pipe in, tracking results, keyframes and relocalisation requests out.

:class:`TrackerNode` is the runtime's view of the tracker: it owns the shared keyframe buffer (it creates it and is
its only appender, see ``ipc.keyframe_buffer``), turns the frontend's per-frame results into messages, applies the
backend's keyframe poses and the tuner's prompts between frames. The SLAM work itself (network, matching, Sim(3)
tracking, fusion, keyframe decisions) is done by a :class:`FrameTracker`, the frontend's component.
:func:`run_tracker_loop` is the process loop around a node; :func:`run_worker` is the process entry.
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import time
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Protocol

import cv2
import numpy as np
import torch

from frontend.config import FrontendConfig
from frontend.keyframes import Frame, Keyframe
from frontend.matching import warm_up
from frontend.network import load_network, make_predictor
from geometry import sim3
from geometry.camera import Intrinsics
from geometry.host import to_numpy
from ipc.config import report
from ipc.keyframe_buffer import KeyframeBuffer, default_layout
from ipc.schema import (
    BUSY_END_OF_STREAM,
    BUSY_SETTING_UP,
    BUSY_TRACKING,
    BUSY_WAITING_FOR_FRAMES,
    Control,
    EndOfStream,
    FrameMsg,
    KeyframeAdded,
    KeyframeUpdated,
    Message,
    PosesUpdated,
    PromptVersion,
    RelocRequest,
    RelocResult,
    Shutdown,
    TrackingState,
)
from ipc.transport import FrameReceiver
from ipc.worker_link import WorkerLink
from model.errors import CheckpointError
from model.prompt_version import PromptVersion as ModelPromptVersion
from model.prompt_version import TrackerPrompt
from model.run_config import ModelConfig, resolve_device

log = logging.getLogger("online3r.tracker")

THUMBNAIL_MAX_SIDE = 160
"""Long side, pixels, of the frame thumbnail each ``TrackingState`` carries for the viewer."""


def thumbnail(rgb: np.ndarray, *, max_side: int = THUMBNAIL_MAX_SIDE) -> np.ndarray:
    """RGB ``uint8 [H, W, 3]`` -> a copy whose long side is at most ``max_side`` pixels (area resampling)."""
    h, w = rgb.shape[:2]
    scale = max_side / max(h, w)
    if scale >= 1.0:
        return np.ascontiguousarray(rgb, dtype=np.uint8).copy()

    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(np.ascontiguousarray(rgb), size, interpolation=cv2.INTER_AREA)


@dataclass
class NewKeyframe:
    """Data of a frame the tracker turned into a keyframe."""

    rgb: np.ndarray
    """``uint8 [H, W, 3]``."""
    pointmap: np.ndarray
    """``float32 [H, W, 3]`` canonical pointmap in the keyframe's camera frame."""
    conf: np.ndarray
    """``float32 [H, W]`` average confidence."""
    T_world_cam: np.ndarray
    """Sim(3) ``[8]`` initial pose."""
    depth: np.ndarray | None = None
    """``float32 [H, W]`` sensor depth of the frame (m, 0 invalid) when the source has it (oracle runs)."""


@dataclass
class RelocKeyframe:
    """A relocalised frame that the tracker turned into a keyframe."""

    keyframe: NewKeyframe
    """Its data."""
    kf_id: int
    """Its keyframe id in the tracker's store."""
    index: int
    """Its frame index."""
    timestamp: float
    """Its timestamp, seconds."""
    intrinsics: list[float] | None = None
    """``[fx, fy, cx, cy]`` when calibrated."""


@dataclass
class FusedKeyframe:
    """A keyframe whose pointmap received a new fused observation."""

    kf_id: int
    """Keyframe id."""
    pointmap: np.ndarray
    """``float32 [H, W, 3]`` in the keyframe's camera frame."""
    conf: np.ndarray
    """``float32 [H, W]`` average confidence."""
    n_fused: int
    """Observations fused so far."""


@dataclass
class TrackResult:
    """What the frontend reports for one frame."""

    state: str
    """``init``, ``tracking``, ``lost`` or ``reloc``."""
    T_world_cam: np.ndarray
    """Sim(3) ``[8]`` pose of the frame."""
    kf_id: int
    """Reference keyframe (-1 none; for a new keyframe: its own id once appended, filled by the node)."""
    T_kf_cam: np.ndarray
    """Sim(3) ``[8]`` pose relative to the reference keyframe."""
    new_keyframe: NewKeyframe | None = None
    """Set when this frame becomes a keyframe."""
    fused: FusedKeyframe | None = None
    """Set when the reference keyframe's map was updated."""
    match_fraction: float = 0.0
    """Fraction of valid matches."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per stage; the first frame may add ``setup`` (building the predictor and compiling the matching
    kernels), which the node reports apart (``setup_seconds``), not as a stage."""


class FrameTracker(Protocol):
    """The frontend component the node drives (one call per frame, plus state pushed in between frames)."""

    def process(self, frame: FrameMsg) -> TrackResult:
        """Track one frame (network, matching, Sim(3) tracking, fusion, keyframe decision)."""
        ...

    def set_keyframe_poses(self, kf_ids: np.ndarray, poses: np.ndarray) -> None:
        """Adopt backend-optimised poses ``[K, 8]`` of keyframes ``kf_ids [K]``."""
        ...

    def set_prompt(self, prompt: np.ndarray, version: int) -> None:
        """Use this prompt ``[n_enc_layers, n_tokens, dim]`` from the next frame on."""
        ...

    def relocalised(self, *, index: int, kf_id: int, T_world_cam: np.ndarray) -> RelocKeyframe | None:
        """The backend relocalised the lost frame ``index`` (matched to keyframe ``kf_id``) at ``T_world_cam``: the
        tracker makes that frame a keyframe and resumes tracking; returns it (None when it was stale)."""
        ...

    # Optional: ``share_keyframe(kf_id, arrays)`` - keyframe ``kf_id`` is final (no more fusion); ``arrays`` are
    # views of its slot in the shared buffer (``rgb``, ``pointmap``, ``conf``, maybe ``depth``) to use instead of
    # the tracker's own copies (see ``FrontendFrameTracker.share_keyframe``).


def _identity8() -> np.ndarray:
    return np.array([0, 0, 0, 0, 0, 0, 1, 1], np.float64)


class TrackerNode:
    """The runtime's tracker: a :class:`FrameTracker` plus the keyframe buffer and the message protocol."""

    ROLE: ClassVar[str] = "tracker"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (PosesUpdated, PromptVersion, RelocResult, Control)

    def __init__(self, tracker: FrameTracker, *, keyframe_dir: str, send_keyframe_arrays: bool = False,
                 initial_prompt: tuple[np.ndarray, int] | None = None) -> None:
        """``send_keyframe_arrays``: also put each keyframe's arrays into its ``KeyframeAdded``, for workers on another
        machine (they keep the keyframe's first map: fused maps are not streamed); local processes read the shared
        buffer, which is then the only copy (``ipc.keyframe_reader``)."""
        self.tracker = tracker
        self.keyframe_dir = keyframe_dir
        self.send_keyframe_arrays = send_keyframe_arrays
        self.buffer: KeyframeBuffer | None = None
        self.prompt_version = 0
        """Prompt version the tracker uses (changes only between frames, see :meth:`_swap_prompt`)."""
        self.initial_prompt = initial_prompt
        self.prompt_state: Any = None
        """``model.prompt_version.TrackerPrompt``: validates offered versions and swaps them in between frames."""
        if initial_prompt is not None:
            self.prompt_state = _tracker_prompt(initial_prompt[0], int(initial_prompt[1]))
            self.prompt_version = int(initial_prompt[1])
        self.prompts_refused = 0
        """Prompt messages refused (stale, non-finite or of another shape)."""
        self.n_tuned = 0
        """Frames tracked on a tuned prompt (version >= 1) by a tracker whose predictor uses the prompt."""
        self.first_tuned_frame: int | None = None
        """Index of the first such frame."""
        self.last_frame_prompt_version: int | None = None
        """Prompt version of the last tracked frame (set at the end of the stream; ``prompt_version`` is then the
        version the run ends on: the newest that arrived before the end)."""
        self.n_frames = 0
        self.n_received = 0
        """Frames received from ingestion (counted before tracking; forwarded in the EndOfStream)."""
        self.n_keyframes = 0
        self.n_shared = 0
        """Keyframes whose arrays the frontend now reads from the buffer (every one but the current)."""
        self.n_reloc_requests = 0
        self.n_lost = 0
        self.n_relocalised = 0
        self.stage_s: dict[str, float] = {}
        self.setup_s = 0.0
        """Seconds the tracker spent on its set-up on the first frame (``TrackResult.timings['setup']``)."""
        self.end: EndOfStream | None = None
        self.paused = False

    # ------------------------------------------------------------------------------------------------ frames

    def handle_frame(self, msg: FrameMsg | EndOfStream) -> list[Message]:
        """Track one frame (or forward the end of the stream, with the count of frames received: the
        acknowledgement ingestion waits for); returns the messages to publish."""
        if isinstance(msg, EndOfStream):
            # between frames, for the last time: the version the run ends on (the backend decodes the keyframes it
            # still has queued with it); the last frame's own version stays in last_frame_prompt_version
            self.last_frame_prompt_version = self.prompt_version
            self._swap_prompt()
            self.end = dataclasses.replace(msg, n_received=self.n_received, prompt_version=(
                self.prompt_version if self.prompt_state is not None else None))
            if not msg.error and self.n_received != msg.n_frames:
                log.error("tracker: received %d frames, ingestion sent %d", self.n_received, msg.n_frames)
            return [self.end]
        self.n_received += 1
        out: list[Message] = []
        if self.n_frames == 0 and self.initial_prompt is not None:
            prompt, version = self.initial_prompt
            out.append(PromptVersion(version=version, prompt=prompt))
        self._swap_prompt()
        t0 = time.perf_counter()
        if self.prompt_state is not None:
            self.prompt_state.begin_frame()
        try:
            res = self.tracker.process(msg)
        finally:
            if self.prompt_state is not None:
                self.prompt_state.end_frame()
        timings = dict(res.timings)
        setup = timings.pop("setup", 0.0)  # the first frame's predictor build and kernel warm-up: not a stage
        self.setup_s += setup
        timings.setdefault("tracker_total", time.perf_counter() - t0 - setup)
        for k, v in timings.items():
            self.stage_s[k] = self.stage_s.get(k, 0.0) + float(v)
        if self.prompt_state is not None and self.prompt_version >= 1 and getattr(self.tracker, "uses_prompt", True):
            self.n_tuned += 1
            if self.first_tuned_frame is None:
                self.first_tuned_frame = int(msg.index)
        kf_id, T_kf_cam = res.kf_id, np.asarray(res.T_kf_cam, np.float64)
        if res.new_keyframe is not None:
            kf_id = self._append(msg.index, msg.timestamp, msg.intrinsics, res.new_keyframe)
            T_kf_cam = _identity8()
            out.append(self._keyframe_added(kf_id, msg.index, msg.timestamp, msg.intrinsics, res.new_keyframe,
                                            frame=msg))
        if res.fused is not None and self.buffer is not None and res.fused.kf_id < len(self.buffer):
            f = res.fused
            self.buffer.write(f.kf_id, pointmap=f.pointmap, conf=f.conf, n_fused=f.n_fused)
            out.append(KeyframeUpdated(kf_id=f.kf_id, n_fused=f.n_fused))
        self._share_final()
        if res.state == "lost":
            self.n_reloc_requests += 1
            out.append(RelocRequest(index=msg.index, timestamp=msg.timestamp, rgb=msg.rgb))
        self.n_lost += res.state == "lost"
        out.append(TrackingState(index=msg.index, timestamp=msg.timestamp, state=res.state,
                                 T_world_cam=np.asarray(res.T_world_cam, np.float64), kf_id=int(kf_id),
                                 T_kf_cam=T_kf_cam, is_keyframe=res.new_keyframe is not None,
                                 n_keyframes=self.n_keyframes, prompt_version=self.prompt_version,
                                 match_fraction=float(res.match_fraction), timings=timings,
                                 rgb=thumbnail(np.asarray(msg.rgb))))
        self.n_frames += 1
        return out

    def _append(self, index: int, timestamp: float, intrinsics: list[float] | None, kf: NewKeyframe) -> int:
        if self.buffer is None:
            h, w = kf.rgb.shape[:2]
            layout = default_layout(height=h, width=w, depth=kf.depth is not None)
            self.buffer = KeyframeBuffer.create(self.keyframe_dir, fields=layout)
        intr = np.full(4, np.nan) if intrinsics is None else np.asarray(intrinsics, np.float64)
        extra = {}
        if "depth" in self.buffer.fields:  # a keyframe without depth in a run with depth: all invalid
            extra["depth"] = kf.depth if kf.depth is not None else np.zeros(kf.rgb.shape[:2], np.float32)
        slot = self.buffer.append(rgb=kf.rgb, pointmap=kf.pointmap, conf=kf.conf, n_fused=1,
                                  frame_index=index, timestamp=timestamp, intrinsics=intr,
                                  T_world_cam=kf.T_world_cam, **extra)
        self.n_keyframes = slot + 1
        return slot

    def _share_final(self) -> None:
        """Hand the frontend the buffer's views of every keyframe before the current one: they are final (the last
        fusion into a keyframe happens on the frame that makes the next one), so the buffer holds their arrays once
        and the tracker process does not keep copies."""
        share = getattr(self.tracker, "share_keyframe", None)
        if share is None or self.buffer is None:
            return
        names = [n for n in ("rgb", "pointmap", "conf", "depth") if n in self.buffer.fields]
        while self.n_shared < self.n_keyframes - 1:
            k = self.n_shared
            share(k, {n: self.buffer.view(k, n) for n in names})
            self.n_shared += 1

    def _keyframe_added(self, kf_id: int, index: int, timestamp: float, intrinsics: list[float] | None,
                        nk: NewKeyframe, frame: FrameMsg | None = None) -> KeyframeAdded:
        # Arrays only for remote workers (copies: the message is sent zero-copy after this returns, while the
        # frontend may fuse into its maps); local processes read them from the shared buffer.
        arrays: dict[str, np.ndarray] = {}
        if self.send_keyframe_arrays:
            arrays = dict(rgb=np.array(nk.rgb), pointmap=np.array(nk.pointmap), conf=np.array(nk.conf))
            if nk.depth is not None:
                arrays["depth"] = np.array(nk.depth)
        if frame is not None and frame.T_world_cam_gt is not None:  # oracle runs: a pose, kept in the message
            arrays["T_world_cam_gt"] = np.array(frame.T_world_cam_gt)
        return KeyframeAdded(kf_id=kf_id, frame_index=index, timestamp=timestamp,
                             T_world_cam=np.asarray(nk.T_world_cam, np.float64), intrinsics=intrinsics, **arrays)

    # ------------------------------------------------------------------------------------------------ bus

    def handle(self, msg: Message) -> list[Message]:
        """Apply backend poses, prompts, relocalisation results and controls."""
        if isinstance(msg, PosesUpdated):
            self.tracker.set_keyframe_poses(np.asarray(msg.kf_ids), np.asarray(msg.T_world_cam))
        elif isinstance(msg, PromptVersion):
            self._offer_prompt(msg)
        elif isinstance(msg, RelocResult):
            if msg.success and msg.T_world_cam is not None:
                r = self.tracker.relocalised(index=msg.index, kf_id=msg.kf_id, T_world_cam=np.array(msg.T_world_cam))
                if r is not None:
                    slot = self._append(r.index, r.timestamp, r.intrinsics, r.keyframe)
                    if slot != r.kf_id:
                        log.warning("keyframe ids diverged: buffer slot %d, tracker keyframe %d", slot, r.kf_id)
                    self.n_relocalised += 1
                    self._share_final()
                    return [self._keyframe_added(slot, r.index, r.timestamp, r.intrinsics, r.keyframe)]
        elif isinstance(msg, Control) and msg.paused is not None:
            self.paused = msg.paused
        return []

    # ------------------------------------------------------------------------------------------------ prompts

    def _offer_prompt(self, msg: PromptVersion) -> None:
        """Queue a prompt message for the next swap if it is a whole, finite, newer version of the right shape."""
        prompt = np.array(msg.prompt, np.float32)
        try:
            # model.prompts.check_prompt: a finite [L, N, D] array
            v = ModelPromptVersion.from_array(prompt, version=int(msg.version))
        except ValueError as exc:  # model.errors.PromptError
            self.prompts_refused += 1
            log.warning("tracker: prompt version %s refused: %s", msg.version, exc)
            return
        if self.prompt_state is None:  # no initial prompt (oracle runs): the first valid message sets the shape
            self.prompt_state = _tracker_prompt(np.zeros_like(prompt), 0)
        before = self.prompt_state.refused
        if not self.prompt_state.offer(v) and self.prompt_state.refused > before:
            self.prompts_refused += 1
            log.warning("tracker: prompt version %d refused (stale or of another shape)", msg.version)

    def _swap_prompt(self) -> None:
        """Between frames: adopt the newest offered prompt; the tracker drops features made with the old one."""
        if self.prompt_state is None:
            return
        new = self.prompt_state.swap()
        if new is not None:
            self.tracker.set_prompt(to_numpy(new.prompt), new.version)
            self.prompt_version = new.version

    def step(self) -> list[Message]:
        """The tracker has no idle work."""
        return []

    def summary(self) -> dict[str, Any]:
        """Counts and per-stage seconds."""
        s: dict[str, Any] = {"frames": self.n_frames, "received": self.n_received, "keyframes": self.n_keyframes,
                             "reloc_requests": self.n_reloc_requests, "lost_frames": self.n_lost,
                             "relocalised": self.n_relocalised, "prompt_version": self.prompt_version,
                             "frames_on_tuned_prompt": self.n_tuned, "first_tuned_frame": self.first_tuned_frame,
                             "last_frame_prompt_version": self.last_frame_prompt_version,
                             "prompts_refused": self.prompts_refused, "keyframes_shared": self.n_shared,
                             "stage_seconds": {k: round(v, 4) for k, v in self.stage_s.items()},
                             "setup_seconds": round(self.setup_s, 3)}
        kernels = getattr(self.tracker, "kernels", None)
        if kernels is not None:
            s["kernels"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in kernels.items()}
        if self.end is not None:
            s.update(input_frames=self.end.n_frames, dropped=self.end.n_dropped, input_error=self.end.error)
        return s

    def close(self) -> None:
        """Unmap the keyframe buffer (the app deletes its files at the end of the run)."""
        if self.buffer is not None:
            self.buffer.close()
            self.buffer = None


def run_tracker_loop(spec: Any, node: TrackerNode, *, info: dict[str, Any] | None = None) -> int:
    """Process loop: bind the frame pipe, handshake, then track frames and apply bus messages until Shutdown.

    Heartbeats say what the tracker does (``ipc.schema.BUSY_*``): ``tracking`` (published at once when frames come
    again), ``waiting for frames`` once the queue has been empty for a heartbeat period, ``end of stream`` after it.
    """
    link = WorkerLink(spec, subscribe=[*node.SUBSCRIBE, Shutdown])
    rx = FrameReceiver(spec.endpoints.frames, queue_size=spec.config.runtime.queue_size)
    code = 0
    try:
        if not link.handshake(info=info):
            return 0 if link.stopping else 1
        state, idle_since = BUSY_TRACKING, time.monotonic()
        while not link.stopping:
            for m in link.poll(timeout_s=0.0):
                if not isinstance(m, Shutdown):
                    for out in node.handle(m):
                        link.publish(out)
            if link.stopping:
                break
            frame = rx.recv(timeout_s=0.01) if node.end is None else None
            if frame is not None:
                if state != BUSY_TRACKING:  # at once: the app must never take a long frame for an idle tracker
                    state = BUSY_TRACKING
                    link.heartbeat(busy=_tracker_busy(state, node), force=True)
                if node.n_received == 0:  # the set-up (loading, kernel compilation) may take minutes: keep beating
                    with link.keep_alive(busy=BUSY_SETTING_UP):
                        outs = node.handle_frame(frame)
                else:
                    outs = node.handle_frame(frame)
                for out in outs:
                    link.publish(out)
                idle_since = time.monotonic()
            elif node.end is not None:
                state = BUSY_END_OF_STREAM
                time.sleep(0.01)
            elif time.monotonic() - idle_since >= spec.heartbeat_s:
                state = BUSY_WAITING_FOR_FRAMES
            link.heartbeat(busy=_tracker_busy(state, node))
    except Exception as exc:
        log.exception("tracker failed")
        link.error(f"tracker failed: {type(exc).__name__}: {exc}")
        code = 1
    finally:
        rx.close()
        summary = node.summary()
        node.close()
        link.finish(summary=summary)
    return code


def _tracker_busy(state: str, node: TrackerNode) -> str:
    """The tracker's ``Heartbeat.busy``: its state and the frame counts."""
    if state == BUSY_END_OF_STREAM and node.end is not None:
        return f"{state} (received {node.n_received} of {node.end.n_frames} frames)"
    return f"{state} (received {node.n_received} frames)"


def _tracker_prompt(prompt: np.ndarray, version: int) -> Any:
    return TrackerPrompt(ModelPromptVersion.from_array(prompt, version=version))


class TrackerUnavailable(RuntimeError):
    """The frontend's tracking component is not available in this installation."""


def stage_sync(device: torch.device | str | None) -> None:
    """Wait for the work queued on ``device`` when it is a CUDA device (``torch.cuda.synchronize``), so that a stage
    timer read next bills asynchronous GPU work to the stage that queued it; nothing on other devices."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


class _TimedPredictor:
    """Wraps a predictor and adds up the seconds spent in it (the ``network`` stage). On a CUDA ``device`` the
    timer synchronises before and after each call (:func:`stage_sync`): kernels are asynchronous, and without it the
    network's time would be billed to the tracking that waits for its outputs."""

    def __init__(self, inner: Any, *, device: torch.device | str | None = None) -> None:
        self.inner = inner
        self.device = device
        self.seconds = 0.0

    def mono(self, view):
        stage_sync(self.device)
        t0 = time.perf_counter()
        try:
            return self.inner.mono(view)
        finally:
            stage_sync(self.device)
            self.seconds += time.perf_counter() - t0

    def pair(self, view1, view2):
        stage_sync(self.device)
        t0 = time.perf_counter()
        try:
            return self.inner.pair(view1, view2)
        finally:
            stage_sync(self.device)
            self.seconds += time.perf_counter() - t0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class FrontendFrameTracker:
    """:class:`FrameTracker` over the frontend's ``frontend.tracker.Tracker`` and a predictor.

    The predictor is built on the first frame, when the working-resolution intrinsics are known: the oracle
    (``frontend.predictor.OraclePredictor``, needs depth and ground truth from the source) or the network adapter,
    both through ``frontend.network.make_predictor``.
    """

    def __init__(self, *, model: ModelConfig, frontend: FrontendConfig,
                 network: tuple[Any, Any, int] | None = None) -> None:
        self.model = model
        """The run's model section (predictor, checkpoint, device)."""
        self.frontend = frontend
        """The frontend's config (matching, tracking, ``use_calib``)."""
        self.network = network
        """``(net, prompt, version)`` already loaded for ``network`` runs (else ``make_predictor`` loads it)."""
        self.tracker: Any = None
        self.predictor: _TimedPredictor | None = None
        self.device: str | None = None
        """The tracking device (the run's ``model.device`` resolved on this machine), set on the first frame."""
        self.H = self.W = 0
        self.kernels: dict[str, Any] | None = None
        """The matching kernels in use (``frontend.matching.warm_up``'s report), once the first frame came."""

    def _build(self, frame: FrameMsg) -> None:
        from frontend.tracker import Tracker  # lazy: frontend/tracker.py may be absent (build_frame_tracker says so)

        h, w = frame.rgb.shape[:2]
        self.H, self.W = h, w
        K = None
        if frame.intrinsics is not None:
            fx, fy, cx, cy = frame.intrinsics
            K = Intrinsics(fx, fy, cx, cy, w, h)
        if self.model.predictor == "oracle" and (
                K is None or frame.depth is None or frame.T_world_cam_gt is None):
            raise ValueError("--predictor oracle needs a source with intrinsics, depth and ground-truth poses "
                             "(e.g. a TUM RGB-D, 7-Scenes or synthetic sequence)")
        self.device = resolve_device(self.model.device)
        inner = make_predictor(self.model, K, network=self.network, output_device=self.device)
        self.predictor = _TimedPredictor(inner, device=self.device)
        if self.frontend.use_calib and K is None:
            raise ValueError("calibrated mode needs intrinsics: the source has none; pass --calib FILE")
        fcfg = self.frontend
        net = getattr(inner, "net", None)
        if net is not None:  # the refinement the network was trained for, where the run sets none
            fcfg = replace(fcfg, matching=fcfg.matching.resolved(net.config))
        self.tracker = Tracker(self.predictor, config=fcfg, intrinsics=K)
        self._warm_up(inner, h, w)

    def _warm_up(self, inner: Any, h: int, w: int) -> None:
        """Compile the matching kernels for this image size before the first frame is tracked
        (``frontend.matching.warm_up``; nothing to do on the eager kernels)."""
        net = getattr(inner, "net", None)
        sizes = getattr(net, "config", None) or getattr(inner, "config", None)  # network or oracle config
        desc_dim = getattr(sizes, "desc_dim", None)
        device = getattr(net, "device", "cpu") if net is not None else "cpu"
        self.kernels = warm_up(self.tracker.config.matching, height=h, width=w, desc_dim=desc_dim, device=device)
        if self.kernels["seconds"] > 0:
            log.info("tracker: matching kernels %s (refinement) / %s (projective) compiled for %dx%d in %.1f s",
                     self.kernels["refine"] or "eager", self.kernels["match"] or "eager", w, h,
                     self.kernels["seconds"])

    def process(self, frame: FrameMsg) -> TrackResult:
        setup = 0.0
        if self.tracker is None:
            t_setup = time.perf_counter()
            self._build(frame)
            setup = time.perf_counter() - t_setup
        assert self.predictor is not None
        net0 = self.predictor.seconds
        t0 = time.perf_counter()
        gt = None
        if frame.T_world_cam_gt is not None:
            gt = sim3.from_matrix(torch.from_numpy(np.array(frame.T_world_cam_gt, np.float64)))
        f = Frame(frame_id=frame.index, timestamp=frame.timestamp, rgb=torch.from_numpy(np.array(frame.rgb)),
                  depth=None if frame.depth is None else torch.from_numpy(np.array(frame.depth, np.float32)),
                  T_WC_gt=gt)
        res = self.tracker.step(f)
        stage_sync(self.device)  # the tracking's own GPU work ends in its stage
        dt = time.perf_counter() - t0
        net = self.predictor.seconds - net0
        first = len(self.tracker.tracks) == 1
        state = "lost" if res.lost else ("init" if first else "tracking")
        T_kf = self.tracker.tracks[-1].T_kf_frame
        new = None
        if res.new_keyframe:
            kf = self.tracker.keyframes[res.kf_index]
            new = _new_keyframe(kf, self.H, self.W)
        fused = None
        if not res.lost and not first:
            k = res.kf_index - 1 if res.new_keyframe else res.kf_index
            kf = self.tracker.keyframes[k]
            fused = FusedKeyframe(kf_id=k, pointmap=to_numpy(kf.X.reshape(self.H, self.W, 3)),
                                  conf=to_numpy(kf.average_conf().reshape(self.H, self.W).float()), n_fused=kf.N)
        return TrackResult(state=state, T_world_cam=to_numpy(res.T_WC), kf_id=res.kf_index,
                           T_kf_cam=to_numpy(T_kf), new_keyframe=new, fused=fused,
                           match_fraction=float(res.match_frac),
                           timings={"network": net, "track": dt - net, **({"setup": setup} if setup else {})})

    def set_keyframe_poses(self, kf_ids: np.ndarray, poses: np.ndarray) -> None:
        if self.tracker is None:
            return
        n = len(self.tracker.keyframes)
        keep = [i for i, k in enumerate(np.asarray(kf_ids).tolist()) if 0 <= k < n]
        if keep:
            self.tracker.keyframes.set_poses([int(kf_ids[i]) for i in keep], torch.from_numpy(np.asarray(poses)[keep]))

    @property
    def uses_prompt(self) -> bool:
        """True when the predictor runs a network that takes the prompt (False for the oracle, or before the first
        frame)."""
        inner = self.predictor.inner if self.predictor is not None else None
        return getattr(inner, "set_prompt", None) is not None

    def set_prompt(self, prompt: np.ndarray, version: int) -> None:
        inner = self.predictor.inner if self.predictor is not None else None
        setter = getattr(inner, "set_prompt", None)
        if setter is None:
            return
        net = getattr(inner, "net", None)
        t = torch.from_numpy(np.array(prompt, np.float32))
        if net is not None:
            t = t.to(device=net.device, dtype=net.dtype)
        setter(t, version)

    def share_keyframe(self, kf_id: int, arrays: dict[str, np.ndarray]) -> None:
        """Keyframe ``kf_id`` is final: read its arrays from these shared-buffer views (``rgb [H, W, 3]``,
        ``pointmap [H, W, 3]``, average ``conf [H, W]``, optional ``depth [H, W]``) and drop the tracker's copies,
        its network input ``img`` included (``None`` from now on: only the current keyframe is ever paired).
        Its map becomes the buffer's average-confidence map with ``N = 1`` (the same ``C / N``)."""
        if self.tracker is None or not 0 <= kf_id < len(self.tracker.keyframes):
            return
        kf = self.tracker.keyframes[kf_id]
        kf.rgb = torch.from_numpy(arrays["rgb"])
        kf.X = torch.from_numpy(arrays["pointmap"]).reshape(-1, 3)
        kf.C = torch.from_numpy(arrays["conf"]).reshape(-1)
        kf.N = kf.N_updates = 1
        kf.img = None
        if "depth" in arrays and kf.depth is not None:
            kf.depth = torch.from_numpy(arrays["depth"])

    def relocalised(self, *, index: int, kf_id: int, T_world_cam: np.ndarray) -> RelocKeyframe | None:
        cand = None if self.tracker is None else self.tracker.reloc_candidate()
        if cand is None or cand[0].frame_id != index:
            return None  # tracking resumed meanwhile, or a later frame is the current candidate
        frame, state = cand
        kf = Keyframe.from_frame(frame, T_WC=torch.from_numpy(np.asarray(T_world_cam, np.float64)), state=state)
        idx = self.tracker.keyframes.append(kf)
        self.tracker.relocalized(idx)
        nk = _new_keyframe(kf, self.H, self.W)
        K = self.tracker.K
        return RelocKeyframe(keyframe=nk, kf_id=idx, index=frame.frame_id, timestamp=frame.timestamp,
                             intrinsics=None if K is None else [K.fx, K.fy, K.cx, K.cy])


def _new_keyframe(kf: Keyframe, h: int, w: int) -> NewKeyframe:
    """The node's view of a frontend keyframe (arrays shared with it, not copied)."""
    return NewKeyframe(rgb=to_numpy(kf.rgb), pointmap=to_numpy(kf.X.reshape(h, w, 3)),
                       conf=to_numpy(kf.average_conf().reshape(h, w).float()), T_world_cam=to_numpy(kf.T_WC),
                       depth=None if kf.depth is None else to_numpy(kf.depth.reshape(h, w).float()))


def build_frame_tracker(config: Any, *, weights: Any = None) -> tuple[FrameTracker, dict[str, Any]]:
    """The frontend tracker for a run's config tree (``app.config.RunConfig``: its ``model`` and ``frontend``
    sections; predictor ``network`` or ``oracle``; ``weights``: the run's shared network weights,
    ``model.shared_weights.SharedWeights``, or None to load the checkpoint), and facts for the log and the Ready
    message (``config``: the frontend's effective config; ``weights``: the shared weights' report)."""
    try:
        import frontend.tracker  # noqa: F401  # lazy on purpose: probes whether the tracker is installed
    except ModuleNotFoundError as exc:
        raise TrackerUnavailable("the frontend tracker (frontend/tracker.py) is not in this installation; "
                                 "online3r-app cannot track without it") from exc
    m: ModelConfig = config.model
    info: dict[str, Any] = {"predictor": m.predictor, "device": resolve_device(m.device)}
    network = None
    if m.predictor == "network":
        network = load_network(m, n_tokens=config.tuning.n_tokens, weights=weights)  # the tuner's prompt shape
        net, prompt, version = network
        if weights is not None:
            info["weights"] = weights.report()
        info["initial_prompt"] = (to_numpy(prompt.float()), version)
        info["network"] = {"enc_depth": net.config.enc_depth, "enc_dim": net.config.enc_embed_dim}
    fft = FrontendFrameTracker(model=m, frontend=config.frontend, network=network)
    info["config"] = report(config, "model", "runtime", frontend=fft.frontend)
    info["prompt_tokens"] = int(info["initial_prompt"][0].shape[1]) if "initial_prompt" in info else None
    return fft, info


def make_node(spec: Any) -> TrackerNode:
    """Build the tracker node a run config asks for (predictor + frontend tracker)."""
    tracker, info = build_frame_tracker(spec.config, weights=spec.weights)
    node = TrackerNode(tracker, keyframe_dir=spec.keyframe_dir, initial_prompt=info.pop("initial_prompt", None),
                       send_keyframe_arrays=bool(spec.config.runtime.remote_roles))
    node.info = info  # type: ignore[attr-defined]
    return node


def run_worker(spec: Any) -> int:
    """Tracker process entry: build the node (a bad checkpoint or prompt is reported as bad input), then loop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    try:
        node = make_node(spec)
    except (ValueError, FileNotFoundError, CheckpointError) as exc:  # user input at fault
        link = WorkerLink(spec)
        link.error(str(exc), bad_input=True)
        link.finish(summary={})
        return 2
    return run_tracker_loop(spec, node, info=getattr(node, "info", None))
