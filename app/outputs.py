"""The run's output folder: trajectory, keyframes, map, prompt, summary, log.

Files written into ``--out`` (every file is written even when the run stopped early; what is missing is said in
``summary.json``):

* ``trajectory.txt`` - every tracked frame, TUM (``timestamp tx ty tz qx qy qz qw``, ``T_world_cam``; the Sim(3)
  scale is not part of the TUM format and is dropped: camera centres and orientations are kept);
* ``keyframes.txt`` - keyframes only, same format;
* ``frames.txt`` - one line per row of ``trajectory.txt``, same order: ``index timestamp kf_id state`` (the frame's
  position in the input after ``--stride``, its reference keyframe, its tracking state), so that a frame can be read
  again from the input (``online3r-export --frames all``);
* ``map.ply`` - binary PLY, float32 ``x y z`` + uint8 ``red green blue``: every keyframe pointmap moved into the world
  with its full Sim(3) pose, points with average confidence above ``conf_threshold`` only;
* ``keyframes/`` - per keyframe ``NNNNNN.png`` (RGB image) and ``NNNNNN.npz`` (``pointmap [H, W, 3]`` float32 in the
  keyframe's camera frame, ``conf [H, W]`` float32, ``T_world_cam [8]``, ``timestamp``, ``frame_index``);
* ``prompt.safetensors`` - the newest visual prompt (tensor ``prompt``), when the run used one;
* ``summary.json`` - counts, frames/s, ``camera`` (source size, the resize and crop to the working images, the
  intrinsics at the working size or null; ``frontend.ingest.Ingestor.camera``), per-stage seconds, tuning
  statistics (``tuning_steps``: every update's losses and seconds), prompt versions, failures,
  relocalisations, device, wall time, exit code, and ``ate_rmse`` / ``trajectory_length`` with ground truth;
* ``run.log`` - the log (written by ``app.lifecycle.setup_logging`` during the run).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import save_file

from app.metrics import ate
from app.outdir import OutputError, prepare_out_dir  # noqa: F401  (re-exported)
from app.recorder import RunRecorder
from evaluation.keyframe_files import write_keyframe_files
from evaluation.ply import PlyWriter, read_ply, write_ply  # noqa: F401  (read_ply, write_ply re-exported)
from evaluation.tum_io import write_tum
from geometry import sim3
from geometry.host import to_numpy
from ipc.keyframe_buffer import KeyframeBuffer, KeyframeBufferError

log = logging.getLogger("online3r.app")


def _tum_rows(poses8: np.ndarray) -> np.ndarray:
    """``[N, 8]`` Sim(3) -> ``[N, 7]`` TUM rows (t, q_xyzw; scale dropped)."""
    p = np.asarray(poses8, np.float64).reshape(-1, 8)
    q = p[:, 3:7] / np.linalg.norm(p[:, 3:7], axis=1, keepdims=True).clip(1e-12)
    return np.concatenate([p[:, :3], q], axis=1)


def _keyframe_data(keyframe_dir: str | None) -> Any:
    if keyframe_dir is None or not Path(keyframe_dir, "header.bin").exists():
        return None

    try:
        return KeyframeBuffer.attach(keyframe_dir, role="app")
    except KeyframeBufferError as exc:
        log.warning("keyframe buffer unreadable: %s", exc)
        return None


def write_outputs(out_dir: Path, rec: RunRecorder, *, keyframe_dir: str | None, conf_threshold: float,
                  ground_truth: tuple[np.ndarray, np.ndarray] | None, extra: dict[str, Any],
                  keyframe_files: bool = True) -> dict[str, Any]:
    """Write every output file; return the summary dict (also written to ``summary.json``).

    ``ground_truth`` is ``(timestamps [M], T_world_cam [M, 4, 4])`` from the source, or None. ``extra`` is merged
    into the summary (device, wall time, exit code, config, ...).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    ts, poses = rec.frame_poses()
    write_tum(out_dir / "trajectory.txt", ts, _tum_rows(poses), header="online3r trajectory: every frame, "
              "T_world_cam")
    _write_frames(out_dir / "frames.txt", rec)
    kf_ids, kf_ts, kf_poses = rec.keyframe_poses()
    write_tum(out_dir / "keyframes.txt", kf_ts, _tum_rows(kf_poses), header="online3r keyframes, T_world_cam")
    pose_of = {int(k): kf_poses[i] for i, k in enumerate(kf_ids)}

    n_points = 0
    buf = _keyframe_data(keyframe_dir)
    # map.ply is written keyframe by keyframe: the app holds one keyframe's points at a time, not the whole map
    ply = PlyWriter(out_dir / "map.ply", colors=True)
    kdir = out_dir / "keyframes"
    if keyframe_files:
        kdir.mkdir(exist_ok=True)
    n_kf_files = 0
    if buf is not None:
        try:
            for slot in range(len(buf)):
                if slot not in pose_of:
                    continue  # appended but never announced (the tracker died in between)
                names = ("rgb", "pointmap", "conf", "timestamp", "frame_index")
                try:
                    d = buf.read(slot, *names)
                except KeyframeBufferError:  # its writer died mid-write: take the bytes as they are
                    log.warning("keyframe %d was being written when its writer stopped; exporting it as is", slot)
                    d = {n: np.array(buf.view(slot, n)) for n in names}
                pose = pose_of[slot]
                pts = d["pointmap"].reshape(-1, 3)
                conf = d["conf"].reshape(-1)
                keep = (conf > conf_threshold) & np.isfinite(pts).all(1)
                world = to_numpy(sim3.act(torch.from_numpy(pose), torch.from_numpy(pts[keep].astype(np.float64))))
                ply.add(world.astype(np.float32), d["rgb"].reshape(-1, 3)[keep])
                if keyframe_files:
                    write_keyframe_files(kdir, slot, rgb=d["rgb"], pointmap=d["pointmap"], conf=d["conf"],
                                         T_world_cam=pose, timestamp=float(d["timestamp"]),
                                         frame_index=int(d["frame_index"]))
                    n_kf_files += 1
        finally:
            buf.close()
            ply.close()
    ply.close()
    n_points = ply.count

    prompt_file = None
    if rec.prompt is not None:
        version = rec.prompt_versions[-1]["version"] if rec.prompt_versions else 0
        save_file({"prompt": np.ascontiguousarray(rec.prompt)}, str(out_dir / "prompt.safetensors"),
                  metadata={"format": "online3r-prompt-1", "version": str(version), "kf_id": ""})
        prompt_file = "prompt.safetensors"

    n_frames = len(rec.frames)
    trk, bk = rec.finished.get("tracker") or {}, rec.finished.get("backend") or {}
    summary: dict[str, Any] = {
        "frames": n_frames,
        "keyframes": len(kf_ids),
        "fps": round(rec.fps(), 3),
        "stage_seconds": {k: round(v, 4) for k, v in sorted(rec.stage_s.items())},
        "stage_ms_per_frame": {k: round(1000 * v / max(n_frames, 1), 3) for k, v in sorted(rec.stage_s.items())},
        "tuning": {"steps": len(rec.tuning_steps), "last": rec.tuning_steps[-1] if rec.tuning_steps else None,
                   "seconds": round(sum(s["seconds"] for s in rec.tuning_steps), 3),
                   # frames the tracker tracked on a tuned prompt (version >= 1), and the version each process
                   # that runs the network ended on (the backend's: the last it decoded edges with)
                   "frames_on_tuned_prompt": trk.get("frames_on_tuned_prompt"),
                   "tuned_frame_share": (round(trk["frames_on_tuned_prompt"] / n_frames, 4)
                                         if n_frames and trk.get("frames_on_tuned_prompt") is not None else None),
                   "final_prompt_version": {"tracker": trk.get("prompt_version"),
                                            "backend": bk.get("prompt_version")}},
        "tuning_steps": rec.tuning_steps,
        "prompt_versions": rec.prompt_versions,
        "prompt_file": prompt_file,
        "failures": rec.failures,
        "relocalisations": rec.n_relocalisations,
        "lost_frames": rec.n_lost,
        "backend_solves": rec.poses_version,
        "map_points": n_points,
        "keyframe_files": n_kf_files,
        "workers": rec.finished,
        "camera": (rec.finished.get("ingest") or {}).get("camera"),
    }
    if ground_truth is not None and n_frames >= 3:
        gt_t, gt_T = ground_truth
        res = ate(ts, poses[:, :3], np.asarray(gt_t), np.asarray(gt_T)[:, :3, 3])
        if res is not None:
            summary["ate_rmse"] = res.ate_rmse
            summary["trajectory_length"] = res.trajectory_length
            summary["ate_matched_frames"] = res.n_matched
            summary["ate_scale"] = res.scale
    summary.update(extra)
    tmp = out_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=_json_default))
    os.replace(tmp, out_dir / "summary.json")
    return summary


def _write_frames(path: Path, rec: RunRecorder) -> None:
    """``frames.txt``: ``index timestamp kf_id state`` per tracked frame, in the order of ``trajectory.txt``."""
    lines = ["# online3r frames: index timestamp kf_id state (rows of trajectory.txt, same order)"]
    for i in sorted(rec.frames):
        f = rec.frames[i]
        lines.append(f"{f.index} {f.timestamp:.6f} {f.kf_id} {f.state}")
    path.write_text("\n".join(lines) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)
