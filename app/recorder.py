"""What the app keeps from a run's messages: every frame's pose, keyframe poses, prompts, statistics, failures.

The same :class:`RunRecorder` is fed by the multiprocess monitor loop (bus messages) and by the single-process
driver (routed messages), so both modes write identical outputs. Frame poses are stored relative to their reference
keyframe (``TrackingState.T_kf_cam``) and re-expressed with the newest keyframe poses when written, so that the
backend's later corrections reach every frame (``T_world_cam = T_world_kf · T_kf_cam``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
import torch

from backend.trajectory import all_frame_poses
from geometry.host import to_numpy
from ipc.schema import (
    EndOfStream,
    Finished,
    KeyframeAdded,
    Message,
    PosesUpdated,
    PromptVersion,
    RelocResult,
    TrackingState,
    TuningStats,
    WorkerError,
)


@dataclass
class FrameRecord:
    """One tracked frame."""

    index: int
    """Frame index."""
    timestamp: float
    """Seconds."""
    state: str
    """Tracking state of the frame."""
    kf_id: int
    """Reference keyframe (-1 none)."""
    T_kf_cam: np.ndarray
    """Sim(3) [8] relative to the keyframe."""
    T_world_cam: np.ndarray
    """Sim(3) [8] at tracking time."""


@dataclass
class KeyframeRecord:
    """One keyframe."""

    kf_id: int
    """Keyframe id (= buffer slot)."""
    frame_index: int
    """Frame that became the keyframe."""
    timestamp: float
    """Seconds."""
    T_world_cam: np.ndarray
    """Newest Sim(3) [8] pose."""


@dataclass
class RunRecorder:
    """Accumulates a run's results from messages (see module docstring)."""

    frames: dict[int, FrameRecord] = field(default_factory=dict)
    """Tracked frames by index."""
    keyframes: dict[int, KeyframeRecord] = field(default_factory=dict)
    """Keyframes by id."""
    prompt: np.ndarray | None = None
    """Newest prompt tensor."""
    prompt_versions: list[dict] = field(default_factory=list)
    """Every prompt version seen (version, time since start, keyframes used)."""
    tuning_steps: list[dict] = field(default_factory=list)
    """Every TuningStats."""
    failures: list[dict] = field(default_factory=list)
    """Worker errors and warnings, and worker deaths noticed by the app."""
    finished: dict[str, dict] = field(default_factory=dict)
    """Finished summaries by role."""
    stage_s: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    """Per-stage seconds summed over frames (from TrackingState.timings)."""
    n_relocalisations: int = 0
    """Successful relocalisations."""
    n_lost: int = 0
    """Frames whose tracking state was ``lost``."""
    poses_version: int = 0
    """Newest PosesUpdated.version."""
    end_of_stream: EndOfStream | None = None
    """The stream's end message, when the app saw it (single-process mode) or the tracker reported it."""
    t_start: float = field(default_factory=time.perf_counter)
    """perf_counter at the start of the run."""
    t_first_frame: float | None = None
    """perf_counter when the first frame was tracked."""
    t_last_frame: float | None = None
    """perf_counter when the last frame was tracked."""

    def handle(self, msg: Message) -> None:
        """Record one message (types the recorder does not need are ignored)."""
        now = time.perf_counter()
        if isinstance(msg, TrackingState):
            self.frames[msg.index] = FrameRecord(msg.index, msg.timestamp, msg.state, msg.kf_id,
                                                 np.array(msg.T_kf_cam, np.float64),
                                                 np.array(msg.T_world_cam, np.float64))
            for k, v in msg.timings.items():
                self.stage_s[k] += float(v)
            if msg.state == "lost":
                self.n_lost += 1
            if self.t_first_frame is None:
                self.t_first_frame = now
            self.t_last_frame = now
        elif isinstance(msg, KeyframeAdded):
            self.keyframes[msg.kf_id] = KeyframeRecord(msg.kf_id, msg.frame_index, msg.timestamp,
                                                       np.array(msg.T_world_cam, np.float64))
        elif isinstance(msg, PosesUpdated):
            if msg.version >= self.poses_version:
                self.poses_version = msg.version
                for kf, pose in zip(np.asarray(msg.kf_ids).tolist(), np.asarray(msg.T_world_cam), strict=True):
                    if kf in self.keyframes:
                        self.keyframes[kf].T_world_cam = np.array(pose, np.float64)
                self.n_relocalisations = max(self.n_relocalisations, int(msg.n_relocalisations))
        elif isinstance(msg, PromptVersion):
            self.prompt = np.array(msg.prompt, np.float32)
            self.prompt_versions.append({"version": msg.version, "t_s": round(now - self.t_start, 3),
                                         "kf_ids": list(msg.kf_ids)})
        elif isinstance(msg, TuningStats):
            self.tuning_steps.append({"version": msg.version, "step": msg.step, "losses": dict(msg.losses),
                                      "seconds": msg.seconds})
        elif isinstance(msg, RelocResult):
            pass  # counted by the backend in PosesUpdated.n_relocalisations
        elif isinstance(msg, WorkerError):
            self.failures.append({"role": msg.role, "message": msg.message, "fatal": msg.fatal,
                                  "bad_input": msg.bad_input, "t_s": round(now - self.t_start, 3)})
        elif isinstance(msg, Finished):
            self.finished[msg.role] = dict(msg.summary)
        elif isinstance(msg, EndOfStream):
            self.end_of_stream = msg

    def note_failure(self, role: str, message: str, *, fatal: bool) -> None:
        """Record a failure the app itself noticed (a worker that died, a timeout)."""
        self.failures.append({"role": role, "message": message, "fatal": fatal, "bad_input": False,
                              "t_s": round(time.perf_counter() - self.t_start, 3)})

    # ---------------------------------------------------------------------------------------------- results

    def frame_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(timestamps [N], T_world_cam [N, 8])`` of every tracked frame in index order, with the newest
        keyframe poses applied (``backend.trajectory.all_frame_poses``); a frame whose keyframe the app never saw
        keeps its pose at tracking time."""
        idx = sorted(self.frames)
        ts = np.array([self.frames[i].timestamp for i in idx], np.float64)
        poses = np.array([self.frames[i].T_world_cam for i in idx], np.float64).reshape(-1, 8)
        kf_ids = sorted(self.keyframes)
        row_of = {k: r for r, k in enumerate(kf_ids)}
        rows = [r for r, i in enumerate(idx) if self.frames[i].kf_id in row_of]  # others keep the tracked pose
        if rows:
            kf_poses = torch.from_numpy(np.stack([self.keyframes[k].T_world_cam for k in kf_ids]))
            kf_index = torch.tensor([row_of[self.frames[idx[r]].kf_id] for r in rows], dtype=torch.long)
            rel = torch.from_numpy(np.stack([self.frames[idx[r]].T_kf_cam for r in rows]))
            poses[rows] = to_numpy(all_frame_poses(kf_poses=kf_poses, kf_index=kf_index, T_kf_cam=rel))
        return ts, poses

    def keyframe_poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(kf_ids [K], timestamps [K], T_world_cam [K, 8])`` in keyframe order."""
        ids = sorted(self.keyframes)
        ts = np.array([self.keyframes[k].timestamp for k in ids], np.float64)
        poses = np.array([self.keyframes[k].T_world_cam for k in ids], np.float64).reshape(-1, 8)
        return np.array(ids, np.int64), ts, poses

    def fps(self) -> float:
        """Tracked frames per second between the first and the last tracked frame (0 with < 2 frames)."""
        if self.t_first_frame is None or self.t_last_frame is None or len(self.frames) < 2:
            return 0.0
        dt = self.t_last_frame - self.t_first_frame
        return (len(self.frames) - 1) / dt if dt > 0 else 0.0
