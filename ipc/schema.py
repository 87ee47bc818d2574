"""Every message the Online3R processes exchange, defined once, with the wire encoding and a schema version.

Wire format (one ZeroMQ multipart message per ``Message``)::

    frame 0   topic   b"<type>|"            (so that SUB prefix filters match one type exactly)
    frame 1   header  msgpack map {"v": SCHEMA_VERSION, "t": type, "f": {plain fields},
                                   "a": [[field, dtype.str, shape], ...]}
    frame 2.. one frame per array field, in the order of "a", sent zero-copy (``copy=False``)

Plain fields are ``int``, ``float``, ``str``, ``bool``, ``None`` and lists / dicts of them. Array fields are numpy
arrays (or ``None``); a receiver gets read-only-by-convention views on the received frame buffers, so it must
``.copy()`` an array it wants to keep after the next receive or to write to. A message whose ``v`` differs from
:data:`SCHEMA_VERSION` is refused with :class:`SchemaError` (never half-decoded).

Sockets (``ipc.transport``): the main process (``app``) runs a broker, an XSUB/XPUB proxy, the **bus**. Every
process publishes on ``bus_in`` and subscribes on ``bus_out``, filtering by topic. Frames go on a separate bounded
PUSH/PULL pipe, ``frames`` (ingestion PUSH connects, tracker PULL binds), so that a slow tracker blocks (replay) or
makes ingestion drop frames (live) without touching the bus.

Who sends what (sender -> receivers, socket):

==================  =======================================  ==============================================
message             sender -> receivers                      socket / meaning
==================  =======================================  ==============================================
Hello               app -> all workers                       bus; repeated until every worker said Ready
Ready               each worker -> app                       bus; answers Hello once its sockets work
Heartbeat           each worker -> app                       bus; every ``heartbeat_s``; liveness
Control             app, viewer -> ingest, tracker, tuner    bus; pause / resume, tuning on-off (ingestion
                                                             starts paused: the app's first Control(paused=False)
                                                             after the handshake lets frames flow)
Shutdown            app -> all workers                       bus; stop now (finish the step, flush, exit)
WorkerError         any worker -> app                        bus; an error the worker reports before exiting
Finished            each worker -> app                       bus; last message of a worker, with its summary
FrameMsg            ingestion -> tracker                     frames pipe; one decoded, resized frame
EndOfStream         ingestion -> tracker                     frames pipe; the source is exhausted (or broken)
                    tracker -> app, ingestion, backend,      bus; forwarded with ``n_received``: the tracker has
                    tuner                                    every frame sent, so ingestion may close its end of
                                                             the pipe (it waits for this, never for a timeout);
                                                             the tuner stops idling between updates
TrackingState       tracker -> app, viewer                   bus; one per processed frame
KeyframeAdded       tracker -> backend, tuner, viewer, app   bus; a new keyframe (also in the keyframe buffer)
KeyframeUpdated     tracker -> viewer                        bus; a keyframe's fused pointmap changed
RelocRequest        tracker -> backend                       bus; tracking is lost, relocalise this frame
RelocResult         backend -> tracker                       bus; outcome of a RelocRequest
PosesUpdated        backend -> tracker, viewer, app          bus; keyframe poses after a global solve
PromptVersion       tuner -> tracker, app, viewer            bus; a new prompt (the tensor itself)
TuningStats         tuner -> app, viewer                     bus; losses and timings of one tuning step
==================  =======================================  ==============================================

Keyframe data lives in the shared keyframe buffer (``ipc.keyframe_buffer``), its only copy for local processes,
which read it through ``ipc.keyframe_reader``; ``KeyframeAdded`` carries the keyframe's image, pointmap, confidence
(and depth) only when a tuner or viewer runs on another machine (``runtime.remote_roles``, ``tcp://`` bus), so that
it has everything without shared memory. Poses are Sim(3) ``[tx, ty, tz, qx, qy, qz, qw, s]`` (``T_world_cam``
unless named otherwise); images RGB ``uint8 [H, W, 3]``; pointmaps ``float32 [H, W, 3]`` in the keyframe's camera
frame; confidences ``float32 [H, W]``.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

SCHEMA_VERSION = 3
"""Bumped whenever a message's fields or meaning change; peers with another version are refused."""

_COPY_BELOW = 65536
"""Arrays smaller than this many bytes are copied into the frame (ZeroMQ copies them anyway)."""


class SchemaError(ValueError):
    """A message could not be encoded or decoded (wrong version, unknown type, wrong fields)."""


@dataclass(frozen=True, kw_only=True)
class Message:
    """Base of every message. Subclasses are registered with :func:`message` and list their array fields."""

    TYPE: ClassVar[str] = ""
    ARRAYS: ClassVar[tuple[str, ...]] = ()

    @property
    def topic(self) -> bytes:
        """The ZeroMQ topic frame of this message type."""
        return topic_of(type(self))


_REGISTRY: dict[str, type[Message]] = {}
M = TypeVar("M", bound=type[Message])


def message(type_name: str, *, arrays: tuple[str, ...] = ()):
    """Class decorator: register a message dataclass under ``type_name`` with the given array fields."""

    def wrap(cls: M) -> M:
        if type_name in _REGISTRY:
            raise SchemaError(f"message type {type_name!r} is defined twice")
        names = {f.name for f in dataclasses.fields(cls)}
        missing = set(arrays) - names
        if missing:
            raise SchemaError(f"{cls.__name__}: array fields {sorted(missing)} are not dataclass fields")
        cls.TYPE = type_name
        cls.ARRAYS = tuple(arrays)
        _REGISTRY[type_name] = cls
        return cls

    return wrap


def topic_of(cls: type[Message]) -> bytes:
    """Topic frame for a message class: ``b"<type>|"``."""
    return cls.TYPE.encode() + b"|"


def message_types() -> dict[str, type[Message]]:
    """All registered message classes by type name (a copy)."""
    return dict(_REGISTRY)


# --------------------------------------------------------------------------------------------------- lifecycle


@message("hello")
@dataclass(frozen=True, kw_only=True)
class Hello(Message):
    """Readiness handshake, app side: sent repeatedly until every expected worker has answered with Ready."""

    run_id: str
    """Identifier of this run; workers ignore Hellos of another run."""
    config: dict = field(default_factory=dict)
    """The run config as plain data, for remote workers that were not started by the app (``app.remote``)."""


@message("ready")
@dataclass(frozen=True, kw_only=True)
class Ready(Message):
    """Readiness handshake, worker side: the worker's sockets work and its component is built."""

    run_id: str
    """The run_id of the Hello being answered."""
    role: str
    """Worker role: ``ingest``, ``tracker``, ``backend``, ``tuner`` or ``viewer``."""
    pid: int
    """Process id of the worker."""
    info: dict = field(default_factory=dict)
    """Free-form facts for the log (device, viewer URL, ...)."""


@message("heartbeat")
@dataclass(frozen=True, kw_only=True)
class Heartbeat(Message):
    """Liveness signal, every ``heartbeat_s`` seconds from every worker."""

    role: str
    """Worker role."""
    pid: int
    """Process id."""
    seq: int
    """Counter, starts at 0."""
    busy: str = ""
    """What the worker is doing: a state, optionally followed by `` (details)``; the app's stall check reads the
    state (:func:`busy_state`) of the tracker and ingestion, which use the ``BUSY_*`` states below."""
    private_bytes: int = 0
    """The worker's private (anonymous) resident memory when it sent the beat (``ipc.memory``: ``RssAnon``; 0 where
    ``/proc`` is missing); the app's telemetry (``output.telemetry_every``) reports it per process."""
    shared_bytes: int = 0
    """Its resident shared-memory pages at that moment (``RssShmem``: the keyframe buffer's pages it touched)."""


BUSY_WAITING_FOR_FRAMES = "waiting for frames"
"""Tracker: its frame queue has been empty for at least one heartbeat period (idle, waiting for input)."""
BUSY_TRACKING = "tracking"
"""Tracker: processing frames (published at once when the tracker leaves ``waiting for frames``)."""
BUSY_SETTING_UP = "setting up for the first frame"
"""Tracker: building its predictor and compiling the matching kernels for the first frame's size (minutes on a slow
CPU's first run; its heartbeats come from a helper thread, ``ipc.worker_link.WorkerLink.keep_alive``)."""
BUSY_END_OF_STREAM = "end of stream"
"""Tracker: the end of the stream arrived and was forwarded; waiting for the app's Shutdown."""
BUSY_PAUSED = "paused"
"""Ingestion: held by a ``Control(paused=True)`` (or before the app's go)."""
BUSY_READING = "reading"
"""Ingestion: reading and resizing the next frame."""
BUSY_BLOCKED = "blocked on a full frame queue"
"""Ingestion (replay): the tracker's queue is full; it waits until the tracker takes a frame."""
BUSY_WAITING_FOR_END_ACK = "waiting for the tracker to acknowledge the end of stream"
"""Ingestion: every frame and the EndOfStream are queued; it keeps its end of the pipe open until the tracker
forwards the EndOfStream on the bus (or a Shutdown comes), so no frame is lost however slow the tracker is."""


def busy_state(busy: str) -> str:
    """The state part of a ``Heartbeat.busy`` string (what precedes `` (``)."""
    return busy.split(" (", 1)[0]


@message("control")
@dataclass(frozen=True, kw_only=True)
class Control(Message):
    """Run control from the app or the viewer. ``None`` fields leave that setting unchanged."""

    paused: bool | None = None
    """Pause (True) or resume (False) frame processing."""
    tuning: bool | None = None
    """Switch prompt tuning on (True) or off (False)."""
    conf_threshold: float | None = None
    """Display / export confidence threshold (average confidence, >= 1)."""


@message("shutdown")
@dataclass(frozen=True, kw_only=True)
class Shutdown(Message):
    """Stop: finish the current step, send Finished, close sockets and exit."""

    reason: str = ""
    """Why (``done``, ``interrupted``, ``backend died``, ...)."""
    drain: bool = False
    """True at the normal end of a run: finish the pending work (queued keyframes, the last solve) first."""


@message("worker_error")
@dataclass(frozen=True, kw_only=True)
class WorkerError(Message):
    """An error a worker reports before it exits (or, with ``fatal=False``, a warning)."""

    role: str
    """Worker role."""
    message: str
    """One-line description, meant for the user."""
    fatal: bool = True
    """True when the worker stops because of it."""
    bad_input: bool = False
    """True when the user's input is at fault (the app then exits with code 2)."""


@message("finished")
@dataclass(frozen=True, kw_only=True)
class Finished(Message):
    """Last message of a worker: its summary (counts, per-stage timings in seconds, statistics)."""

    role: str
    """Worker role."""
    summary: dict = field(default_factory=dict)
    """Plain-data summary merged into ``summary.json`` under the role's name."""


# --------------------------------------------------------------------------------------------------- frames


@message("frame", arrays=("rgb", "depth", "T_world_cam_gt"))
@dataclass(frozen=True, kw_only=True)
class FrameMsg(Message):
    """One decoded, resized frame from ingestion to the tracker."""

    index: int
    """Frame index in the (strided) stream, from 0."""
    source_index: int
    """Index of the frame in the source before striding."""
    timestamp: float
    """Timestamp in seconds (as written to the TUM trajectory)."""
    rgb: np.ndarray
    """Network-size image, RGB ``uint8 [H, W, 3]``."""
    intrinsics: list[float] | None = None
    """``[fx, fy, cx, cy]`` in pixels of the resized image, when the source or ``--calib`` gives them."""
    depth: np.ndarray | None = None
    """Ground-truth depth ``float32 [H, W]`` metres (0 = invalid) at the resized size; only for the oracle."""
    T_world_cam_gt: np.ndarray | None = None
    """Ground-truth pose ``float64 [4, 4]`` when the source has it (oracle predictor, evaluation)."""
    t_read: float = 0.0
    """``time.perf_counter()`` when ingestion finished reading the frame (latency measurement)."""


@message("end_of_stream")
@dataclass(frozen=True, kw_only=True)
class EndOfStream(Message):
    """No more frames. ``error`` says why the source ended early (truncated video, unreadable file), else empty."""

    n_frames: int
    """Frames sent before this message."""
    n_dropped: int = 0
    """Frames dropped because the tracker lagged (live mode only)."""
    error: str = ""
    """Empty when the source ended normally; else a one-line description."""
    n_received: int = -1
    """Frames the tracker received before this message: set by the tracker when it forwards the message on the bus
    (its acknowledgement of the end); -1 on the frame pipe. A replay with ``n_received != n_frames`` lost frames."""
    prompt_version: int | None = None
    """Prompt version the run ends on: set by the tracker when it forwards the message, after its last swap (the
    newest version that reached it before the end; None: no prompt, or on the frame pipe). The backend decodes its
    remaining keyframes with this version, not with the versions the tuner publishes later (those go to the saved
    prompt)."""


# --------------------------------------------------------------------------------------------------- tracker


@message("tracking_state", arrays=("T_world_cam", "T_kf_cam", "rgb"))
@dataclass(frozen=True, kw_only=True)
class TrackingState(Message):
    """The tracker's result for one frame. ``T_kf_cam`` lets the app re-express every frame after backend solves."""

    index: int
    """Frame index."""
    timestamp: float
    """Frame timestamp, seconds."""
    state: str
    """``init``, ``tracking``, ``lost`` or ``reloc``."""
    T_world_cam: np.ndarray
    """Sim(3) ``float64 [8]``, the frame's pose in the world at tracking time."""
    kf_id: int
    """Reference keyframe the frame was tracked against (-1 if none)."""
    T_kf_cam: np.ndarray
    """Sim(3) ``float64 [8]``, the frame's pose relative to that keyframe."""
    is_keyframe: bool
    """True when this frame became a new keyframe."""
    n_keyframes: int
    """Keyframes so far."""
    prompt_version: int = 0
    """Prompt version used for this frame (0 = no prompt / initial)."""
    match_fraction: float = 0.0
    """Fraction of valid matches against the keyframe."""
    timings: dict = field(default_factory=dict)
    """Per-stage seconds for this frame (e.g. ``{"network": .., "match": .., "track": ..}``)."""
    rgb: np.ndarray | None = None
    """Optional small thumbnail of the frame, RGB ``uint8 [h, w, 3]`` (long side at most
    ``frontend.worker.THUMBNAIL_MAX_SIDE`` pixels), for the viewer's current-frame panel."""


@message("keyframe_added", arrays=("rgb", "pointmap", "conf", "T_world_cam", "depth", "T_world_cam_gt"))
@dataclass(frozen=True, kw_only=True)
class KeyframeAdded(Message):
    """A new keyframe (already in the shared keyframe buffer at slot ``kf_id``; arrays here only for remote workers)."""

    kf_id: int
    """Keyframe id, 0, 1, 2, ... (equals its slot in the keyframe buffer)."""
    frame_index: int
    """Index of the frame that became this keyframe."""
    timestamp: float
    """Its timestamp, seconds."""
    T_world_cam: np.ndarray
    """Sim(3) ``float64 [8]`` initial pose."""
    rgb: np.ndarray | None = None
    """``uint8 [H, W, 3]``; may be None when every receiver is local."""
    pointmap: np.ndarray | None = None
    """``float32 [H, W, 3]`` canonical pointmap in the keyframe's camera frame."""
    conf: np.ndarray | None = None
    """``float32 [H, W]`` average confidence (>= 1)."""
    intrinsics: list[float] | None = None
    """``[fx, fy, cx, cy]`` of the network-size image, when the source gives them."""
    depth: np.ndarray | None = None
    """``float32 [H, W]`` sensor depth (m, 0 invalid) of the keyframe; only with the oracle predictor."""
    T_world_cam_gt: np.ndarray | None = None
    """``float64 [4, 4]`` ground-truth pose of the keyframe; only with the oracle predictor."""


@message("keyframe_updated", arrays=("pointmap", "conf"))
@dataclass(frozen=True, kw_only=True)
class KeyframeUpdated(Message):
    """A keyframe's fused pointmap / confidence changed (arrays optional; the buffer has them locally)."""

    kf_id: int
    """Keyframe id."""
    n_fused: int
    """Number of pointmaps fused into it so far."""
    pointmap: np.ndarray | None = None
    """``float32 [H, W, 3]`` in the keyframe's camera frame, or None."""
    conf: np.ndarray | None = None
    """``float32 [H, W]`` average confidence, or None."""


@message("reloc_request", arrays=("rgb",))
@dataclass(frozen=True, kw_only=True)
class RelocRequest(Message):
    """Tracking is lost: the backend should try to relocalise this frame against the keyframe graph."""

    index: int
    """Frame index."""
    timestamp: float
    """Frame timestamp, seconds."""
    rgb: np.ndarray
    """``uint8 [H, W, 3]`` image of the frame."""


@message("reloc_result", arrays=("T_world_cam",))
@dataclass(frozen=True, kw_only=True)
class RelocResult(Message):
    """Outcome of a RelocRequest."""

    index: int
    """Frame index of the request."""
    success: bool
    """True when the frame was relocalised."""
    kf_id: int = -1
    """Keyframe the frame was attached to (-1 on failure)."""
    T_world_cam: np.ndarray | None = None
    """Sim(3) ``float64 [8]`` pose found, or None."""


# --------------------------------------------------------------------------------------------------- backend


@message("poses_updated", arrays=("kf_ids", "T_world_cam", "edges"))
@dataclass(frozen=True, kw_only=True)
class PosesUpdated(Message):
    """Keyframe poses after a global solve (also written to the keyframe buffer's ``T_world_cam`` field)."""

    version: int
    """Counter of backend solves, from 1."""
    kf_ids: np.ndarray
    """``int64 [K]`` keyframe ids."""
    T_world_cam: np.ndarray
    """``float64 [K, 8]`` Sim(3) poses of those keyframes."""
    edges: np.ndarray | None = None
    """``int64 [E, 2]`` keyframe-graph edges (i, j), for display."""
    n_relocalisations: int = 0
    """Successful relocalisations so far."""
    solve_seconds: float = 0.0
    """Wall seconds of the solve that produced these poses (``backend.backend.Backend.optimise``)."""


# --------------------------------------------------------------------------------------------------- tuner


@message("prompt_version", arrays=("prompt",))
@dataclass(frozen=True, kw_only=True)
class PromptVersion(Message):
    """A new visual prompt from the tuner; the tracker switches to it between frames."""

    version: int
    """Monotonic prompt version, from 1 (0 = the initial prompt)."""
    prompt: np.ndarray
    """``float32 [n_enc_layers, n_tokens, dim]`` prompt tokens."""
    kf_ids: list[int] = field(default_factory=list)
    """Keyframes the tuning step used."""


@message("tuning_stats")
@dataclass(frozen=True, kw_only=True)
class TuningStats(Message):
    """Statistics of one tuning step."""

    version: int
    """Prompt version produced by the step."""
    step: int
    """Tuning step counter."""
    losses: dict = field(default_factory=dict)
    """Loss values by name (e.g. ``{"local": .., "global": ..}``)."""
    seconds: float = 0.0
    """Wall time of the step."""


# --------------------------------------------------------------------------------------------------- encoding


def _plain(value: Any, where: str) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain(v, where) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v, where) for k, v in value.items()}
    raise SchemaError(f"{where}: {type(value).__name__} cannot be sent as a plain field; use an array field")


def encode(msg: Message) -> list[Any]:
    """Encode ``msg`` into the list of multipart frames (topic, header, arrays...). Arrays are not copied."""
    cls = type(msg)
    if cls.TYPE not in _REGISTRY or _REGISTRY[cls.TYPE] is not cls:
        raise SchemaError(f"{cls.__name__} is not a registered message")
    plain: dict[str, Any] = {}
    arrays_meta: list[list[Any]] = []
    buffers: list[Any] = []
    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        where = f"{cls.TYPE}.{f.name}"
        if f.name in cls.ARRAYS:
            if value is None:
                continue
            arr = np.asarray(value)
            if arr.dtype.hasobject:
                raise SchemaError(f"{where}: object arrays cannot be sent")
            arr = np.ascontiguousarray(arr)
            arrays_meta.append([f.name, arr.dtype.str, list(arr.shape)])
            buffers.append(arr.tobytes() if arr.nbytes < _COPY_BELOW else memoryview(arr.reshape(-1).view(np.uint8)))
        else:
            plain[f.name] = _plain(value, where)
    header = msgpack.packb({"v": SCHEMA_VERSION, "t": cls.TYPE, "f": plain, "a": arrays_meta}, use_bin_type=True)
    return [topic_of(cls), header, *buffers]


def _buffer(frame: Any) -> Any:
    return frame.buffer if hasattr(frame, "buffer") else frame


def _array_meta(cls: type[Message], item: Any) -> tuple[str, np.dtype, tuple[int, ...]]:
    """One array's (name, dtype, shape) from a header, checked: a declared array field, a plain numeric dtype, a
    shape of non-negative ints."""
    if not (isinstance(item, list | tuple) and len(item) == 3):
        raise SchemaError(f"{cls.TYPE}: an array description is not (name, dtype, shape)")
    name, dtype, shape = item
    if name not in cls.ARRAYS:
        raise SchemaError(f"{cls.TYPE}: {name!r} is not an array field")
    try:
        dt = np.dtype(dtype)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"{cls.TYPE}.{name}: {dtype!r} is not a dtype ({exc})") from None
    if dt.hasobject or dt.kind not in "biufc":
        raise SchemaError(f"{cls.TYPE}.{name}: dtype {dt} cannot be received")
    if not (isinstance(shape, list | tuple) and all(type(x) is int and x >= 0 for x in shape)):
        raise SchemaError(f"{cls.TYPE}.{name}: shape {shape!r} is not a list of non-negative ints")
    return name, dt, tuple(shape)


_SCALARS = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,)}
"""Plain field annotations checked on decode, and the Python types a decoded value may have."""


@functools.cache
def _scalar_fields(cls: type[Message]) -> dict[str, tuple[tuple[type, ...], bool]]:
    """Plain fields annotated ``int``, ``float``, ``str`` or ``bool`` (or ``X | None``): name -> (types, optional)."""
    out = {}
    for f in dataclasses.fields(cls):
        ann = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        parts = [p.strip() for p in ann.split("|")]
        optional = "None" in parts
        parts = [p for p in parts if p != "None"]
        if len(parts) == 1 and parts[0] in _SCALARS and f.name not in cls.ARRAYS:
            out[f.name] = (_SCALARS[parts[0]], optional)
    return out


def _check_plain_types(cls: type[Message], kwargs: dict[str, Any]) -> None:
    for name, (types, optional) in _scalar_fields(cls).items():
        if name not in kwargs:
            continue
        v = kwargs[name]
        if (v is None and optional) or isinstance(v, types):
            continue
        raise SchemaError(f"{cls.TYPE}.{name}: a {type(v).__name__} where the schema has "
                          f"{' or '.join(t.__name__ for t in types)}")


def decode(frames: list[Any]) -> Message:
    """Decode multipart frames (``bytes`` or ``zmq.Frame``) into a message; arrays are views on the frames."""
    if len(frames) < 2:
        raise SchemaError(f"a message needs at least a topic and a header frame, got {len(frames)} frame(s)")
    try:
        header = msgpack.unpackb(bytes(_buffer(frames[1])), raw=False)
    except Exception as exc:  # msgpack raises several types
        raise SchemaError(f"message header is not valid msgpack: {exc}") from exc
    if not isinstance(header, dict) or "v" not in header:
        raise SchemaError("message header has no schema version; is the peer an Online3R process?")
    if header["v"] != SCHEMA_VERSION:
        raise SchemaError(f"message schema version {header['v']} does not match ours ({SCHEMA_VERSION}); "
                          "run every process from the same Online3R version")
    cls = _REGISTRY.get(header.get("t"))
    if cls is None:
        raise SchemaError(f"unknown message type {header.get('t')!r}")
    meta = header.get("a", [])
    if not isinstance(meta, list) or len(frames) != 2 + len(meta):
        n = len(meta) if isinstance(meta, list) else "no"
        raise SchemaError(f"{cls.TYPE}: header lists {n} arrays but {len(frames) - 2} array frames came")
    fields = header.get("f", {})
    if not isinstance(fields, dict):
        raise SchemaError(f"{cls.TYPE}: header fields are not a mapping")
    kwargs: dict[str, Any] = dict(fields)
    for item, frame in zip(meta, frames[2:], strict=True):
        name, dt, shape = _array_meta(cls, item)
        buf = _buffer(frame)
        n = int(np.prod(shape)) if shape else 1
        if len(memoryview(buf).cast("B")) != n * dt.itemsize:
            raise SchemaError(f"{cls.TYPE}.{name}: {len(buf)} bytes do not hold shape {shape} of {dt}")
        kwargs[name] = np.frombuffer(buf, dtype=dt).reshape(shape)
    _check_plain_types(cls, kwargs)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"{cls.TYPE}: fields do not match the schema ({exc})") from exc
