"""The single-process tracking loop: frames through one :class:`~frontend.tracker.Tracker`, no backend.

:func:`track_frames` is the loop that the evaluations share (the training's tracking check,
``training.track_eval``, and the tuner's tracking-with-tuning harness, ``tuner.tracking_run``):

* one ``Tracker.step`` per frame, in order;
* the run stops at the first lost frame (there is no relocalisation without the backend);
* after every frame that made a keyframe, an optional hook runs (inline prompt tuning reads the tracker's
  keyframes there and offers a new prompt version);
* a version queued in an optional ``model.prompt_version.TrackerPrompt`` is swapped into the tracker's predictor
  between frames, never during one (each frame is predicted with one pinned version).

:func:`rigid_trajectory` turns the tracked Sim(3) poses into the rigid ``T_world_cam [N, 4, 4]`` that trajectory
files and the ATE evaluation use.

Two single-process runs do not use this loop, on purpose. ``app.single`` (``--single-process``) drives the same
``Node`` objects as the multiprocess run through messages (the tracker node's ``handle_frame``, then the backend's
and the tuner's ``handle`` / ``step``), with relocalisation and the shared keyframe buffer: its per-frame step is
the tracker node, not a bare ``Tracker``. ``tuner.inline`` (Algorithm 1 with pose-free fusion on a fixed keyframe
schedule) does not track at all.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from frontend.errors import FrontendError
from frontend.keyframes import Frame
from frontend.tracker import FrameResult, Tracker
from geometry import sim3
from geometry.host import to_numpy
from model.prompt_version import TrackerPrompt

__all__ = ["KeyframeHook", "TrackingLoopResult", "rigid_trajectory", "track_frames"]

KeyframeHook = Callable[[Tracker, FrameResult], None]
"""Called as ``hook(tracker, result)`` after a frame that made keyframe ``result.kf_index`` (its data is
``tracker.keyframes[result.kf_index]``; the one before it is now complete)."""


@dataclass
class TrackingLoopResult:
    """Outcome of :func:`track_frames` (the poses are the tracker's: ``Tracker.trajectory``)."""

    frames: int
    """Frames fed to the tracker (the lost one included)."""
    lost: bool
    """True when the run stopped at a lost frame."""
    tracking_s: float
    """Wall time of the ``Tracker.step`` calls, seconds."""
    between_s: float
    """Wall time between frames (the keyframe hook and the prompt swaps), seconds."""
    seconds: float
    """Wall time of the whole loop, reading the frames included, seconds."""


def track_frames(tracker: Tracker, frames: Iterable[Frame], *, max_frames: int | None = None,
                 on_keyframe: KeyframeHook | None = None, prompt: TrackerPrompt | None = None) -> TrackingLoopResult:
    """Feed ``frames`` (``frontend.keyframes.Frame``: ``rgb uint8 [H, W, 3]`` at the tracker's resolution, optional
    ``depth [H, W]`` metres and ground-truth ``T_WC_gt [8]`` = ``T_world_cam``) to ``tracker``, at most
    ``max_frames`` of them (None: all; no frame beyond them is read), stopping after the first lost frame.

    ``on_keyframe`` runs after each frame that made a keyframe (see :data:`KeyframeHook`). With ``prompt``, each
    frame runs between ``prompt.begin_frame()`` and ``prompt.end_frame()``, and after the hook a queued version
    (``prompt.offer``) is swapped in with ``tracker.predictor.set_prompt(prompt, version)``, so the next frame
    uses it. The poses are read afterwards from ``tracker.trajectory()`` (or :func:`rigid_trajectory`)."""
    if max_frames is not None and max_frames < 0:
        raise FrontendError(f"max_frames must be >= 0 (or None for all frames), got {max_frames}")
    n, lost = 0, False
    t_track = t_between = 0.0
    t_start = time.perf_counter()
    for frame in itertools.islice(frames, max_frames):
        if prompt is not None:
            prompt.begin_frame()
        t0 = time.perf_counter()
        res = tracker.step(frame)
        t_track += time.perf_counter() - t0
        if prompt is not None:
            prompt.end_frame()
        n += 1
        if res.lost:
            lost = True
            break
        t0 = time.perf_counter()
        if res.new_keyframe and on_keyframe is not None:
            on_keyframe(tracker, res)
        if prompt is not None and (new := prompt.swap()) is not None:
            tracker.predictor.set_prompt(new.prompt, new.version)  # type: ignore[attr-defined]
        t_between += time.perf_counter() - t0
    return TrackingLoopResult(frames=n, lost=lost, tracking_s=t_track, between_s=t_between,
                              seconds=time.perf_counter() - t_start)


def rigid_trajectory(tracker: Tracker) -> tuple[list[float], np.ndarray]:
    """The tracked frames' ``(timestamps [N], T_world_cam float64 [N, 4, 4])`` from the current keyframe poses, each
    a rigid transform: the Sim(3) scale is divided out of the rotation block and the camera centre kept, as the
    trajectory files store poses (the ATE's Sim(3) alignment recovers the scale). Frames processed while lost are
    left out (``Tracker.trajectory``)."""
    _, ts, T = tracker.trajectory()
    if not ts:
        return [], np.zeros((0, 4, 4))
    est = to_numpy(sim3.to_matrix(T.double()))
    R = est[:, :3, :3]
    est[:, :3, :3] = R / np.cbrt(np.linalg.det(R))[:, None, None]
    return ts, est
