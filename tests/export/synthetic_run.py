"""A run folder written from a known camera (no tracking): what ``online3r-app`` writes, with exact ground truth.

The cameras move along x and turn a little about y; every keyframe's pointmap is the pinhole back-projection of a
smooth depth map with the true intrinsics (integer pixel centres), optionally with noise; keyframe poses carry a
Sim(3) scale, as the tracker's do. The input is a folder of images at a source size whose centre crop (the
``image_size 0`` plan) is the working image, so ``--frames all`` and ``--images source`` can read it again.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from evaluation.tum_io import write_tum
from frontend.ingest import plan_resize
from geometry import sim3


@dataclass
class SyntheticRun:
    """A written synthetic run and its truth."""

    path: Path
    """The run folder."""
    K: tuple[float, float, float, float]
    """True ``(fx, fy, cx, cy)`` at the working size, integer pixel centres."""
    T_world_cam: np.ndarray
    """``[N, 8]`` Sim(3) of every frame (keyframes with their scale)."""
    kf_frames: list[int]
    """Frame index of each keyframe, in keyframe order."""
    source_frames: list[np.ndarray]
    """The input's images, ``uint8 [Hs, Ws, 3]``."""
    crop: tuple[int, int, int, int]
    """``(left, top, width, height)`` of the working image in the source."""


def yaw_pose(angle: float, t: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Sim(3) ``[8]``: rotation ``angle`` (rad) about the camera's y axis, centre ``t``, scale ``scale``."""
    q = np.array([0.0, np.sin(angle / 2), 0.0, np.cos(angle / 2)])
    return np.concatenate([np.asarray(t, np.float64), q, [scale]])


def make_run(root: Path, *, n_frames: int = 6, kf_every: int = 3, f: float = 90.0, source_size=(136, 100),
             calibrated: bool = True, record_camera: bool = True, noise: float = 0.0, seed: int = 0,
             lost: tuple[int, ...] = ()) -> SyntheticRun:
    """Write a run folder under ``root/run`` and its input under ``root/input``."""
    rng = np.random.default_rng(seed)
    run, inp = root / "run", root / "input"
    (run / "keyframes").mkdir(parents=True)
    inp.mkdir(parents=True)
    sw, sh = source_size
    plan = plan_resize(sw, sh, size=0)
    left, top, W, H = plan.crop
    cx, cy = (W - 1) / 2, (H - 1) / 2
    poses = np.stack([yaw_pose(0.04 * i, [0.06 * i, 0.01 * i, 0.0], 1.0 if i % kf_every else 1.0 + 0.1 * i)
                      for i in range(n_frames)])
    sources = []
    for i in range(n_frames):
        img = rng.integers(0, 256, (sh // 4 + 1, sw // 4 + 1, 3), dtype=np.uint8)
        img = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_NEAREST)
        sources.append(img)
        cv2.imwrite(str(inp / f"{i:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    kf_frames = list(range(0, n_frames, kf_every))
    for kf_id, i in enumerate(kf_frames):
        z = 2.0 + 0.4 * np.sin(u / 9.0 + i) + 0.3 * v / H
        pm = np.stack([(u - cx) / f * z, (v - cy) / f * z, z], -1)
        if noise:
            pm[..., :2] *= 1.0 + noise * rng.standard_normal((H, W, 1))
        conf = (2.0 + rng.random((H, W))).astype(np.float32)
        conf[:3, :3] = 1.0  # a few pixels below the run's threshold: not part of the map
        rgb = np.ascontiguousarray(sources[i][top:top + H, left:left + W])
        cv2.imwrite(str(run / "keyframes" / f"{kf_id:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        np.savez(run / "keyframes" / f"{kf_id:06d}.npz", pointmap=pm.astype(np.float32), conf=conf,
                 T_world_cam=poses[i], timestamp=np.float64(i / 30), frame_index=np.int64(i))
    ts = np.arange(n_frames) / 30.0
    write_tum(run / "trajectory.txt", ts, poses, header="synthetic")
    lines = ["# index timestamp kf_id state"]
    for i in range(n_frames):
        lines.append(f"{i} {ts[i]:.6f} {i // kf_every} {'lost' if i in lost else 'tracking'}")
    (run / "frames.txt").write_text("\n".join(lines) + "\n")
    summary = {"frames": n_frames, "keyframes": len(kf_frames),
               "config": {"source": {"video": None, "dataset": str(inp), "dataset_format": "auto", "camera": None,
                                     "calib": None, "max_frames": None, "stride": 1},
                          "model": {"image_size": 0}, "output": {"conf_threshold": 1.5},
                          "calibrated": calibrated}}
    if record_camera:
        summary["camera"] = {"source_size": [sw, sh], "resized": list(plan.resized), "crop": list(plan.crop),
                             "size": [W, H], "intrinsics": [f, f, cx, cy] if calibrated else None}
    (run / "summary.json").write_text(json.dumps(summary))
    return SyntheticRun(run, (f, f, cx, cy), poses, kf_frames, sources, plan.crop)


def world_points(pose8: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points ``[N, 3]`` in the world under Sim(3) ``pose8``."""
    return sim3.act(torch.from_numpy(np.asarray(pose8, np.float64)), torch.from_numpy(p_cam)).numpy()
