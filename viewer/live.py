"""The live viewer component: takes the runtime's bus messages and draws the newest state.

``LiveViewer.handle(msg)`` only records a message (cheap, never blocks); ``LiveViewer.step()`` draws what is
pending, at most ``max_update_hz`` times a second. Between two draws newer state replaces older state: only the
newest tracked frame is drawn as the current camera (all of them still extend the trajectory), only the newest
fused pointmap of each keyframe and the newest backend poses are sent. So when the browser side is slow the
viewer skips updates instead of queueing them, and the tracker (another process, publishing on an unbounded bus
that this loop drains every iteration) never waits for it.

Keyframe arrays come from ``KeyframeAdded`` / ``KeyframeUpdated`` when they carry them, else from the shared
keyframe buffer (``ipc.keyframe_buffer``) when one is attached.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ipc.keyframe_reader import KeyframeReader, KeyframeUnavailable
from ipc.schema import (
    Control,
    Finished,
    KeyframeAdded,
    KeyframeUpdated,
    Message,
    PosesUpdated,
    Shutdown,
    TrackingState,
    TuningStats,
)
from viewer.controls import Command
from viewer.errors import ViewerError
from viewer.server import Viewer
from viewer.state import FrameData, KeyframeData, RunStats, TuningSample

log = logging.getLogger(__name__)

SUBSCRIBE: tuple[type[Message], ...] = (TrackingState, KeyframeAdded, KeyframeUpdated, PosesUpdated, TuningStats,
                                        Control, Finished)
"""Bus messages the viewer listens to (``PromptVersion`` is not among them: its tensor is of no use here)."""


@dataclass
class LiveCounters:
    """What the component has seen and drawn (for tests, logs and the worker's summary)."""

    received: int = 0
    """Messages handled."""
    frames_seen: int = 0
    """TrackingState messages handled."""
    frames_drawn: int = 0
    """Of those, drawn as the current camera (the rest were replaced by newer ones before a draw)."""
    keyframes_drawn: int = 0
    """Keyframe clouds sent (added or refreshed)."""
    pose_updates_drawn: int = 0
    """Backend pose updates applied."""
    draws: int = 0
    """Calls of ``step`` that drew something."""
    rejected: int = 0
    """Updates not drawn because their data was malformed (logged as warnings)."""
    clients_max: int = 0
    """Most browsers connected at once, sampled at each step (benchmarks check that theirs was there)."""


class LiveViewer:
    """The viewer process's component, an ``ipc.worker_link.Node``: ``handle`` records a message, ``step`` draws
    when due and returns the browsers' ``Control`` requests to publish.

    Not thread-safe for ``handle``/``step`` (one loop drives it); browser commands arrive from viser's threads and
    are queued until the next ``step``.
    """

    ROLE: ClassVar[str] = "viewer"
    """Worker role."""
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = SUBSCRIBE
    """Message types the viewer handles."""

    def __init__(self, viewer: Viewer, *, keyframe_buffer=None, clock: Callable[[], float] = time.monotonic,
                 owns_viewer: bool = False) -> None:
        """Draw into ``viewer``. ``keyframe_buffer``: the shared keyframe buffer's directory (attached when first
        needed; keyframe arrays are read there, ``ipc.keyframe_reader``) or None (a remote viewer: keyframe messages
        then carry their arrays). With ``owns_viewer`` :meth:`close` also stops the viewer's web server."""
        self._owns_viewer = owns_viewer
        self.viewer = viewer
        self.config_report: dict = {}
        """Run-config sections the worker read besides the viewer's own (``ipc.config.report``), for :attr:`info`."""
        self.counters = LiveCounters()
        self._reader = KeyframeReader(keyframe_buffer, role="viewer", attach_timeout_s=0.0)
        self._clock = clock
        self._period = 1.0 / viewer.config.max_update_hz
        self._last_draw = -float("inf")
        self._new_kfs: dict[int, KeyframeAdded] = {}
        self._kf_updates: dict[int, KeyframeUpdated] = {}
        self._intrinsics: dict[int, list[float] | None] = {}
        self._poses: dict[int, np.ndarray] = {}
        self._frame: TrackingState | None = None
        self._frame_rgb: np.ndarray | None = None
        self._trajectory_dirty = False
        self._positions: dict[int, np.ndarray] = {}
        self._tuning: list[TuningStats] = []
        self._stats = RunStats()
        self._stats_dirty = True
        self._rate: collections.deque[tuple[float, int]] = collections.deque(maxlen=30)
        self._start_sent = False
        self._outbox: collections.deque[Control] = collections.deque()
        self._outbox_lock = threading.Lock()

    def panels_stats(self) -> RunStats:
        """A copy of the statistics as last drawn or pending."""
        return RunStats(**vars(self._stats))

    def close(self) -> None:
        """Release the keyframe buffer if this component attached it, and stop the viewer if it owns it."""
        self._reader.close()
        if self._owns_viewer:
            self.viewer.close()

    # ------------------------------------------------------------------------------------------ browser side

    def on_command(self, cmd: Command) -> None:
        """Queue a browser command as a ``Control`` message (called from viser's threads)."""
        msg = {"pause": Control(paused=True), "resume": Control(paused=False),
               "tuning_on": Control(tuning=True), "tuning_off": Control(tuning=False)}[cmd.name]
        with self._outbox_lock:
            self._outbox.append(msg)

    def take_controls(self) -> list[Control]:
        """Control messages from browsers since the last call, oldest first (the worker publishes them)."""
        with self._outbox_lock:
            out = list(self._outbox)
            self._outbox.clear()
        return out

    # ------------------------------------------------------------------------------------------ bus side

    def handle(self, msg: Message) -> list[Message]:
        """Record one bus message for the next draw (cheap; arrays of keyframes are copied). Returns ``[]``."""
        self._record(msg)
        return []

    def step(self) -> list[Message]:
        """Draw what is pending if due; return the ``Control`` messages browsers asked for since the last step.

        With ``wait_for_browser_s`` > 0 the first step that sees a browser also returns ``Control(paused=False)``,
        which starts a run the app is holding for a browser (a run already going ignores it)."""
        clients = self.viewer.n_clients()
        self.counters.clients_max = max(self.counters.clients_max, clients)
        start = []
        if clients and not self._start_sent and self.viewer.config.wait_for_browser_s > 0:
            self._start_sent = True
            start = [Control(paused=False)]
        self.draw()
        return start + list(self.take_controls())

    def summary(self) -> dict:
        """Counts of messages handled and updates drawn, and the viewer's URL."""
        return {"url": self.viewer.url, **dataclasses.asdict(self.counters)}

    @property
    def info(self) -> dict:
        """Facts for the app's log and console (the viewer's URL and port) and its effective config."""
        return {"url": self.viewer.url, "port": self.viewer.port,
                "config": {**self.config_report, "viewer": dataclasses.asdict(self.viewer.config)}}

    def _record(self, msg: Message) -> None:
        self.counters.received += 1
        if isinstance(msg, TrackingState):
            self._on_tracking(msg)
        elif isinstance(msg, KeyframeAdded):
            self._new_kfs[msg.kf_id] = _copy_arrays(msg)
            self._intrinsics[msg.kf_id] = msg.intrinsics
        elif isinstance(msg, KeyframeUpdated):
            self._kf_updates[msg.kf_id] = _copy_arrays(msg)
        elif isinstance(msg, PosesUpdated):
            ids = np.asarray(msg.kf_ids).reshape(-1)
            T = np.asarray(msg.T_world_cam, np.float64).reshape(-1, 8)
            for i, t in zip(ids.tolist(), T, strict=True):
                self._poses[int(i)] = t.copy()
            self._stats.backend_iterations = max(self._stats.backend_iterations, int(msg.version))
            self._stats.relocalisations = max(self._stats.relocalisations, int(msg.n_relocalisations))
            self._stats_dirty = True
        elif isinstance(msg, TuningStats):
            self._tuning.append(msg)
            self._stats.prompt_version = max(self._stats.prompt_version, int(msg.version))
            self._stats_dirty = True
        elif isinstance(msg, Control):
            if msg.paused is not None:
                self._stats.paused = bool(msg.paused)
            if msg.tuning is not None:
                self._stats.tuning_enabled = bool(msg.tuning)
            self._stats_dirty = True
        elif isinstance(msg, Shutdown):
            self.draw(force=True)  # the final state, whatever the rate limit says
        elif isinstance(msg, Finished) and msg.role == "tracker":
            self._stats.status = "finished"
            self._stats_dirty = True

    def _on_tracking(self, msg: TrackingState) -> None:
        self.counters.frames_seen += 1
        self._frame = msg
        rgb = getattr(msg, "rgb", None)  # the schema may carry a small image; use it when present
        self._frame_rgb = None if rgb is None else np.array(rgb)
        self._trajectory_dirty = True
        now = self._clock()
        self._rate.append((now, int(msg.index)))
        s = self._stats
        s.frames = max(s.frames, int(msg.index) + 1)
        s.keyframes = max(s.keyframes, int(msg.n_keyframes))
        s.prompt_version = max(s.prompt_version, int(msg.prompt_version))
        s.status = msg.state
        if len(self._rate) >= 2 and self._rate[-1][0] > self._rate[0][0]:
            (t0, i0), (t1, i1) = self._rate[0], self._rate[-1]
            s.fps = (i1 - i0) / (t1 - t0)
        self._stats_dirty = True
        centre = np.asarray(msg.T_world_cam, np.float64).reshape(8)[:3]
        if msg.state != "lost" and np.all(np.isfinite(centre)):
            self._positions[int(msg.index)] = centre.copy()

    # ------------------------------------------------------------------------------------------ drawing

    def due(self) -> bool:
        """True when a draw is allowed now (``max_update_hz``) and something is pending."""
        pending = (self._new_kfs or self._kf_updates or self._poses or self._frame is not None or self._tuning
                   or self._stats_dirty or self._trajectory_dirty)
        return bool(pending) and self._clock() - self._last_draw >= self._period

    def draw(self, *, force: bool = False) -> bool:
        """Draw everything pending if due (or ``force``); returns True when something was drawn."""
        if not (force or self.due()):
            return False
        self._last_draw = self._clock()
        v = self.viewer
        for kf_id in sorted(self._new_kfs):
            kf = self._keyframe_data(self._new_kfs[kf_id])
            if kf is not None and self._guard(f"keyframe {kf_id}", v.add_keyframe, kf):
                self.counters.keyframes_drawn += 1
                self._kf_updates.pop(kf_id, None)
        if self._new_kfs:
            # new browsers start looking at the whole map; the first few keyframes also move the connected ones
            v.frame_map(move_clients=len(v.scene.keyframe_ids) <= 3)
        self._new_kfs.clear()
        known = set(v.scene.keyframe_ids)
        for kf_id, upd in sorted(self._kf_updates.items()):
            if kf_id in known:
                self._guard(f"update of keyframe {kf_id}", self._refresh_keyframe, kf_id, upd)
        self._kf_updates = {k: u for k, u in self._kf_updates.items() if k not in known}
        if self._poses:
            if self._guard("backend poses", v.set_poses, self._poses):
                self.counters.pose_updates_drawn += 1
            self._poses = {k: p for k, p in self._poses.items() if k not in known}
        if self._frame is not None:
            f = self._frame
            self._guard(f"frame {f.index}", v.scene.set_current,
                        FrameData(index=f.index, T_world_cam=None if f.state == "lost" else f.T_world_cam,
                                  rgb=None, timestamp=f.timestamp))
            if self._frame_rgb is not None:
                self._guard(f"image of frame {f.index}", v.panels.set_current_image, self._frame_rgb)
            self.counters.frames_drawn += 1
            self._frame = None
        if self._trajectory_dirty and self._positions:
            self._guard("trajectory", v.set_trajectory, np.stack([self._positions[i] for i in sorted(self._positions)]))
            self._trajectory_dirty = False
        for t in self._tuning:
            v.add_tuning(TuningSample(keyframe=max(self._stats.keyframes, len(known)),
                                      terms={str(k): float(x) for k, x in t.losses.items()
                                             if isinstance(x, (int, float))},
                                      prompt_version=int(t.version)))
        self._tuning.clear()
        if self._stats_dirty:
            self._stats.keyframes = max(self._stats.keyframes, len(v.scene.keyframe_ids))
            v.set_stats(RunStats(**vars(self._stats)))
            self._stats_dirty = False
        self.counters.draws += 1
        return True

    def _guard(self, what: str, fn, *args) -> bool:
        """Run one drawing call; a malformed message is logged and skipped instead of stopping the viewer."""
        try:
            fn(*args)
            return True
        except ViewerError as e:
            self.counters.rejected += 1
            log.warning("viewer: %s not drawn: %s", what, e)
            return False

    def _read(self, kf_id: int, *names: str, msg: Message | None = None) -> dict[str, np.ndarray] | None:
        """Arrays of a keyframe (``ipc.keyframe_reader``); None, with a warning, when they cannot be had: a keyframe
        the viewer cannot read is not drawn, the run goes on."""
        try:
            return self._reader.read(kf_id, *names, msg=msg)
        except KeyframeUnavailable as exc:
            self.counters.rejected += 1
            log.warning("viewer: keyframe %d not drawn: %s", kf_id, exc)
            return None

    def _keyframe_data(self, msg: KeyframeAdded) -> KeyframeData | None:
        got = self._read(msg.kf_id, "rgb", "pointmap", "conf", msg=msg)
        if got is None:
            return None
        pm, conf, rgb = got["pointmap"], got["conf"], got["rgb"]
        intr = msg.intrinsics
        fy = float(intr[1]) if intr else None
        return KeyframeData(kf_id=msg.kf_id, T_world_cam=np.asarray(msg.T_world_cam, np.float64),
                            points_cam=pm, conf=conf, rgb=rgb, frame_index=msg.frame_index, fy=fy)

    def _refresh_keyframe(self, kf_id: int, upd: KeyframeUpdated) -> None:
        if not self._reader.shared and (upd.pointmap is None or upd.conf is None):
            return  # a remote viewer keeps the first map unless the update carries one
        got = self._read(kf_id, "pointmap", "conf", msg=upd)
        if got is None:
            return
        pm, conf = got["pointmap"], got["conf"]
        if self.viewer.scene.update_cloud(kf_id, points_cam=pm, conf=conf):
            self.counters.keyframes_drawn += 1


def _copy_arrays(msg):
    """The same message with its array fields copied out of the receive buffers."""
    changes = {name: np.array(getattr(msg, name)) for name in type(msg).ARRAYS if getattr(msg, name) is not None}
    return dataclasses.replace(msg, **changes) if changes else msg
