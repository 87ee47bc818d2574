"""Reading a finished run's output folder (written by ``online3r-app``) into what the viewer draws.

Layout read (see ``app/outputs.py``): ``keyframes/NNNNNN.png`` (RGB image) and ``keyframes/NNNNNN.npz``
(``pointmap [H, W, 3]`` float32 in the keyframe's camera frame, ``conf [H, W]``, ``T_world_cam [8]`` Sim(3),
``timestamp``, ``frame_index``); ``trajectory.txt`` (TUM, every frame); ``summary.json`` (counts, tuning). When a
run has no ``keyframes/`` folder, ``map.ply`` (world frame) is shown as a single cloud.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evaluation.keyframe_files import KeyframeFileError, keyframe_paths, read_keyframe_file
from evaluation.tum_io import TrajectoryFileError, read_tum
from viewer.convert import pose_from_matrix
from viewer.errors import ViewerError
from viewer.ply import read_ply
from viewer.state import KeyframeData, RunStats, TuningSample

IDENTITY = np.array([0, 0, 0, 0, 0, 0, 1, 1], np.float64)
"""The Sim(3) identity ``[t, q_xyzw, s]``."""


@dataclass
class RunFiles:
    """A finished run as the viewer shows it."""

    keyframes: list[KeyframeData] = field(default_factory=list)
    """Keyframes in id order (or one pseudo-keyframe holding ``map.ply``)."""
    trajectory: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """Camera centres ``[N, 3]`` of every tracked frame, world frame."""
    stats: RunStats = field(default_factory=RunStats)
    """Counts from ``summary.json``."""
    tuning: list[TuningSample] = field(default_factory=list)
    """Tuning steps recorded in ``summary.json`` (only the last one when the run did not keep them all)."""
    notes: list[str] = field(default_factory=list)
    """What was missing or skipped, for the user."""


def _read_keyframe(npz: Path) -> KeyframeData:
    try:
        f = read_keyframe_file(npz)
    except KeyframeFileError as e:
        raise ViewerError(str(e)) from e
    T = pose_from_matrix(f.T_world_cam.reshape(4, 4)) if f.T_world_cam.shape == (16,) else f.T_world_cam
    # no usable image: grey, so that the cloud still shows
    rgb = np.full((*f.pointmap.shape[:2], 3), 160, np.uint8) if f.rgb is None else f.rgb
    return KeyframeData(kf_id=f.kf_id, T_world_cam=T, points_cam=f.pointmap, conf=f.conf, rgb=rgb,
                        frame_index=f.frame_index).validate()


def _trajectory(path: Path, notes: list[str]) -> np.ndarray:
    if not path.exists():
        notes.append(f"no {path.name}: no trajectory drawn")
        return np.zeros((0, 3))

    try:
        _, poses = read_tum(path)
    except TrajectoryFileError as e:
        notes.append(f"trajectory not drawn: {e}")
        return np.zeros((0, 3))
    return poses[:, :3]


def _summary(path: Path, notes: list[str]) -> tuple[RunStats, list[TuningSample]]:
    stats = RunStats(status="finished", tuning_enabled=False)
    if not path.exists():
        notes.append("no summary.json: statistics not shown")
        return stats, []
    try:
        s = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        notes.append(f"summary.json unreadable ({e}): statistics not shown")
        return stats, []
    if not isinstance(s, dict):
        return stats, []

    def num(key, kind=int):
        v = s.get(key)
        return kind(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else kind(0)

    versions = [v.get("version", 0) for v in s.get("prompt_versions") or [] if isinstance(v, dict)]
    tuning = s.get("tuning") if isinstance(s.get("tuning"), dict) else {}
    tuned = bool(versions) or bool(tuning.get("steps")) or bool(s.get("tuning_steps"))
    stats = RunStats(fps=num("fps", float), frames=num("frames"), keyframes=num("keyframes"),
                     backend_iterations=num("backend_solves"), relocalisations=num("relocalisations"),
                     prompt_version=int(max(versions, default=0)), tuning_enabled=tuned, status="finished")
    steps = s.get("tuning_steps") or tuning.get("history") or ([tuning["last"]] if tuning.get("last") else [])
    samples = []
    for i, step in enumerate(steps):
        if isinstance(step, dict) and isinstance(step.get("losses"), dict):
            terms = {str(k): float(v) for k, v in step["losses"].items() if isinstance(v, (int, float))}
            x = step.get("keyframes", step.get("step", i + 1))
            samples.append(TuningSample(keyframe=int(x), terms=terms, prompt_version=int(step.get("version", 0))))
    return stats, samples


def read_run(out_dir: Path) -> RunFiles:
    """Read a finished run's folder. Raises ``ViewerError`` when it holds neither keyframes nor a map."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise ViewerError(f"{out_dir} is not a folder; pass the --out folder of an online3r-app run")
    run = RunFiles()
    for f in keyframe_paths(out_dir / "keyframes"):
        run.keyframes.append(_read_keyframe(f))
    if not run.keyframes:
        ply = out_dir / "map.ply"
        if not ply.exists():
            raise ViewerError(f"{out_dir} has no keyframes/*.npz and no map.ply; is it an online3r-app output folder?")
        pts, rgb = read_ply(ply)
        if len(pts) == 0:
            raise ViewerError(f"{ply} holds no points and {out_dir} has no keyframes/ to show")
        rgb = np.full((len(pts), 3), 160, np.uint8) if rgb is None else rgb
        run.keyframes.append(KeyframeData(kf_id=0, T_world_cam=IDENTITY.copy(), points_cam=pts[None],
                                          conf=np.ones((1, len(pts)), np.float32), rgb=rgb[None]))
        run.notes.append("no keyframes/ folder: showing map.ply (no per-keyframe clouds or frustums)")
    run.trajectory = _trajectory(out_dir / "trajectory.txt", run.notes)
    run.stats, run.tuning = _summary(out_dir / "summary.json", run.notes)
    if not run.stats.keyframes:
        run.stats.keyframes = len(run.keyframes)
    return run
