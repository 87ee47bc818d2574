"""Test doubles of the tracker, backend and tuner nodes, to test the runtime (lifecycle, faults, outputs) on its own.

They are NOT SLAM: the tracker reads the ground-truth pose and depth that ingestion attaches in oracle mode, the
backend re-publishes the poses it was given, the tuner publishes a prompt per keyframe. Selected through
``RuntimeConfig.worker_modules`` (``{"tracker": "tests.app.app_doubles", ...}``); the module is importable in spawned
workers because pytest puts this folder on ``sys.path`` and spawn passes ``sys.path`` on. ``ONLINE3R_TEST_SLOW``
(seconds) slows every tracked frame so that fault tests can act mid-run.
"""

from __future__ import annotations

import os
import time
from typing import Any, ClassVar

import numpy as np
import torch

from frontend.worker import NewKeyframe, TrackerNode, TrackResult, run_tracker_loop
from geometry import sim3
from ipc.config import report
from ipc.schema import KeyframeAdded, Message, PosesUpdated, PromptVersion, TrackingState, TuningStats
from ipc.worker_link import run_node
from model.run_config import resolve_device

KF_EVERY = 5


class GroundTruthTracker:
    """Pose = ground truth; every KF_EVERY-th frame becomes a keyframe with the depth backprojected."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.kf_poses: dict[int, np.ndarray] = {}
        self.n = 0
        self.delay_s = delay_s
        self.prompt_version = 0

    def process(self, frame) -> TrackResult:
        if self.delay_s:
            time.sleep(self.delay_s)
        if frame.T_world_cam_gt is not None:
            T = sim3.from_matrix(torch.from_numpy(np.asarray(frame.T_world_cam_gt))).numpy()
        else:  # no ground truth (a video): a straight line
            T = np.array([0.01 * frame.index, 0, 0, 0, 0, 0, 1, 1], np.float64)
        new = None
        if self.n % KF_EVERY == 0:
            h, w = frame.rgb.shape[:2]
            fx, fy, cx, cy = frame.intrinsics or (w, w, (w - 1) / 2, (h - 1) / 2)
            v, u = np.mgrid[0:h, 0:w].astype(np.float32)
            z = frame.depth if frame.depth is not None else np.ones((h, w), np.float32)
            pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1).astype(np.float32)
            conf = np.where(z > 0, 3.0, 1.0).astype(np.float32)
            new = NewKeyframe(rgb=frame.rgb.copy(), pointmap=pts, conf=conf, T_world_cam=T)
            self.kf_poses[self.n // KF_EVERY] = T
        kf = (self.n // KF_EVERY)
        T_kf = self.kf_poses[kf]
        rel = sim3.relative(torch.from_numpy(T_kf), torch.from_numpy(T)).numpy()
        self.n += 1
        return TrackResult(state="tracking", T_world_cam=T, kf_id=kf, T_kf_cam=rel, new_keyframe=new,
                           match_fraction=1.0, timings={"gt_lookup": 1e-4})

    def set_keyframe_poses(self, kf_ids, poses) -> None:
        for k, p in zip(kf_ids.tolist(), poses, strict=True):
            self.kf_poses[k] = np.array(p)

    def set_prompt(self, prompt, version) -> None:
        self.prompt_version = version

    def relocalised(self, *, index, kf_id, T_world_cam):
        return None  # the double never loses track


def make_node(spec) -> Any:
    """The double of ``spec.role``; its ``info`` reports the run-config sections the real worker reads, typed as the
    real one derives them (``ipc.config.report``), for the leaf test (``tests/app/test_config_leaves.py``)."""
    cfg = spec.config
    if spec.role == "tracker":
        delay = float(os.environ.get("ONLINE3R_TEST_SLOW", "0"))
        node: Any = TrackerNode(GroundTruthTracker(delay), keyframe_dir=spec.keyframe_dir)
        node.info = {"config": report(cfg, "model", "runtime", "frontend")}
    elif spec.role == "backend":
        node = EchoBackend()
        node.info = {"config": report(cfg, "model", "runtime",
                                      backend=cfg.backend.for_device(resolve_device(cfg.model.device)),
                                      matching=cfg.frontend.matching)}
    elif spec.role == "tuner":
        node = CountingTuner()
        node.info = {"config": report(cfg, "model", "runtime", "tuning")}
    elif spec.role == "viewer":
        node = ViewerDouble()
        node.info = {"config": report(cfg, "runtime", "viewer")}
    else:
        raise ValueError(spec.role)
    return node


def run_worker(spec) -> int:
    node = make_node(spec)
    if spec.role == "tracker":
        return run_tracker_loop(spec, node, info=node.info)
    return run_node(spec, node, info=node.info)


class ViewerDouble:
    """Counts what it would draw."""

    ROLE: ClassVar[str] = "viewer"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (TrackingState, KeyframeAdded)

    def __init__(self) -> None:
        self.seen = 0

    def handle(self, msg: Message) -> list[Message]:
        self.seen += 1
        return []

    def step(self) -> list[Message]:
        return []

    def summary(self) -> dict:
        return {"seen": self.seen}

    def close(self) -> None:
        pass


class EchoBackend:
    """Publishes PosesUpdated with the poses of the keyframes seen so far, once per new keyframe (in step)."""

    ROLE: ClassVar[str] = "backend"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (KeyframeAdded,)

    def __init__(self) -> None:
        self.poses: dict[int, np.ndarray] = {}
        self.pending = 0
        self.version = 0

    def handle(self, msg: Message) -> list[Message]:
        if isinstance(msg, KeyframeAdded):
            self.poses[msg.kf_id] = np.array(msg.T_world_cam)
            self.pending += 1
        return []

    def step(self) -> list[Message]:
        if not self.pending:
            return []
        self.pending = 0
        self.version += 1
        ids = sorted(self.poses)
        return [PosesUpdated(version=self.version, kf_ids=np.array(ids), T_world_cam=np.stack([self.poses[i]
                                                                                                for i in ids]))]

    def summary(self) -> dict:
        return {"solves": self.version}

    def close(self) -> None:
        pass


class CountingTuner:
    """One prompt version per keyframe."""

    ROLE: ClassVar[str] = "tuner"
    SUBSCRIBE: ClassVar[tuple[type[Message], ...]] = (KeyframeAdded,)

    def __init__(self) -> None:
        self.pending: list[int] = []
        self.version = 0

    def handle(self, msg: Message) -> list[Message]:
        if isinstance(msg, KeyframeAdded):
            self.pending.append(msg.kf_id)
        return []

    def step(self) -> list[Message]:
        if not self.pending:
            return []
        kf = self.pending.pop(0)
        self.version += 1
        return [PromptVersion(version=self.version, prompt=np.full((2, 4, 8), self.version, np.float32),
                              kf_ids=[kf]),
                TuningStats(version=self.version, step=self.version, losses={"local": 1.0 / self.version},
                            seconds=0.001)]

    def summary(self) -> dict:
        return {"versions": self.version}

    def close(self) -> None:
        pass
