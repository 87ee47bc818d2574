"""One ``online3r-app`` run from a validated config: checks, mode, processes, outputs, exit code."""

from __future__ import annotations

import logging
import platform
import shutil
import socket
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from app import demo
from app.bus import check_bus, open_bus
from app.checkpoints import (
    OFFICIAL_NAME,
    OFFICIAL_URL,
    CheckpointChoice,
    bundled,
    demo_input_size,
    fallback_warning,
    find_checkpoint,
    kind_of,
)
from app.checks import check_checkpoint, check_file, check_prompt_file
from app.config import RunConfig
from app.keep_viewer import live_port, look_again_line, serve_final_map, should_keep
from app.lifecycle import (
    EXIT_BAD_INPUT,
    EXIT_INTERNAL,
    EXIT_OK,
    BadInput,
    StopFlag,
    load_role,
    setup_logging,
)
from app.outdir import OutputError, prepare_out_dir
from app.outputs import write_outputs
from app.runtime import run_multiprocess
from app.single import run_single_process
from frontend.ingest import open_run_source
from frontend.sources import SourceError
from ipc import fake_cuda
from ipc.keyframe_buffer import default_buffer_dir, folder_buffer_dir
from ipc.memory import MemoryProbe
from ipc.transport import TransportError, make_runtime_dir
from model.run_config import DeviceError, resolve_device
from tuner.objective import NO_TRUTH

log = logging.getLogger("online3r.app")


@dataclass
class Resolved:
    """What :func:`resolve` settled besides the config it completed in place."""

    notes: list[str]
    """Lines to tell the user first (console and log), in order."""
    checkpoint: CheckpointChoice | None
    """The network checkpoint of the run and how it was found (None: no network runs)."""


def resolve_inputs(cfg: RunConfig) -> list[str]:
    """:func:`resolve`'s notes (the config completed in place). Raises BadInput."""
    return resolve(cfg).notes


def resolve(cfg: RunConfig) -> Resolved:
    """Resolve ``--demo``, the checkpoint (``app.checkpoints``: ``--checkpoint``, else the official one where users
    put it, else the bundled demo network, said loudly), the image size and the tuning mode in place, and check the
    given files. Raises BadInput."""
    notes: list[str] = []
    src, model = cfg.source, cfg.model
    demo_run = src.demo
    if src.demo:
        seq = demo.demo_sequence()
        if seq is None:
            raise BadInput(f"the bundled demo sequence is not installed (expected at {demo.DEMO_SEQUENCE}); "
                           "run on your own input with --video FILE or --dataset DIR")
        src.dataset, src.demo = str(seq), False
        if model.checkpoint is None and model.predictor == "network" and (
                demo.demo_checkpoint() is None or not demo.DEMO_NETWORK_TRACKS):
            model.predictor = "oracle"
            why = "not installed" if demo.demo_checkpoint() is None else "not trained well enough to track yet"
            notes.append(f"demo: the bundled demo network is {why}, so this demo tracks with the ORACLE predictor "
                         "(ground-truth depth and poses of the demo sequence), not a network; pass --checkpoint "
                         "FILE to track with a network")
    if cfg.calibrated is None:
        cfg.calibrated = demo_run
        if demo_run:  # the first thing a demo run says
            notes.insert(0, "demo: calibrated mode (the demo sequence ships its intrinsics); pass --uncalibrated to "
                         "track without them")
        cfg.validate()  # the derived use_calib leaves follow
    if cfg.tuning.mode == "auto":  # not given: tuning a prompt the oracle tracker never uses would only burn CPU
        cfg.tuning = replace(cfg.tuning, mode="off" if model.predictor == "oracle" else "full")
        if model.predictor == "oracle":
            notes.append("tuning is off by default with the oracle predictor (its tracker does not use the "
                         "prompt); pass --tuning full to tune the network's prompt on the oracle's maps anyway")
    if src.video is not None:
        check_file(src.video, what="video")
    if src.dataset is not None and not Path(src.dataset).exists():
        raise BadInput(f"dataset {src.dataset} does not exist; pass a dataset sequence folder")
    if src.calib is not None:
        check_file(src.calib, what="--calib file")
    uses_network = model.predictor == "network" or cfg.tuning.mode != "off"
    if model.prompt is not None:
        check_prompt_file(model.prompt)  # read now, whether or not a worker reads it later
        if not uses_network:
            notes.append(f"--prompt {model.prompt} is a valid prompt but goes unused: the oracle predictor does not "
                         "use a prompt and tuning is off; pass --tuning full to tune from it")
    first: list[str] = []  # said before everything else
    choice: CheckpointChoice | None = None
    if model.checkpoint is not None:
        p = check_checkpoint(model.checkpoint)
        choice = CheckpointChoice(str(p.resolve()), kind_of(p), "--checkpoint")
    elif uses_network:
        choice = None if demo_run else find_checkpoint()
        if choice is None:
            choice = bundled()
            if choice is not None and not demo_run and model.predictor == "network":
                first = fallback_warning()
        if choice is None and model.predictor == "network":
            raise BadInput("no --checkpoint given and the bundled demo network is not installed; pass "
                           f"--checkpoint FILE (a MASt3R checkpoint: {OFFICIAL_NAME}, from {OFFICIAL_URL}) or "
                           "--predictor oracle")
    if choice is not None:
        # the tuner's too (workers never import app); a file the user named or put somewhere is checked now
        model.checkpoint = choice.path if choice.found == "bundled" else str(check_checkpoint(choice.path))
        if not first:
            first = [choice.line()]
    demo_net = choice is not None and choice.kind == "demo" and not demo_run
    long_side = max(demo_input_size())
    if model.image_size is None:
        model.image_size = 0 if demo_run else (long_side if demo_net else 512)
    elif demo_net and model.image_size != long_side:
        w, h = demo_input_size()
        size = {0: "the source's own size", 224: "224x224"}.get(model.image_size, f"long side {model.image_size}")
        first.append(f"warning: the demo network was trained at {w}x{h}; --image-size {model.image_size} runs it "
                     f"at {size}, where it is untested (leave --image-size out to run it at its own size)")
    return Resolved(first + notes, choice)


_NO_INTRINSICS = ("--calibrated needs the camera intrinsics and {what} has none; pass --calib FILE (a YAML with fx, "
                  "fy, cx, cy) or run uncalibrated (without --calibrated)")


def _check_truth_target(cfg: RunConfig, probe: Any) -> None:
    """The diagnostic ``tuning.target ground_truth`` needs ground-truth depth and intrinsics in the frames: the
    probe's first frame must have both (BadInput, exit 2, before anything starts; the probe is closed)."""
    if cfg.tuning.target != "ground_truth":
        return
    first = next(iter(probe), None)
    if first is None or getattr(first, "depth", None) is None or getattr(first, "intrinsics", None) is None:
        probe.close()
        lacks = "no frame" if first is None else ("no depth" if first.depth is None else "no intrinsics")
        raise BadInput(f"{NO_TRUTH} ({cfg.source.video or cfg.source.dataset}: {lacks})")


def _probe_ports(host: str, port: int) -> None:
    """Fail early (before the slow imports) when a tcp bus port is taken; the broker's bind stays the real test."""
    for p in (port, port + 1):
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, p))
            except OSError as exc:
                raise BadInput(f"tcp://{host}:{p} is already in use ({exc.strerror}); pick another --bus-port or "
                               "stop the other program") from exc


def choose_roles(cfg: RunConfig) -> tuple[list[str], list[str]]:
    """Roles to run and warnings about the ones left out."""
    overrides = cfg.runtime.worker_modules
    roles, notes = ["ingest", "tracker"], []
    if load_role("backend", overrides) is None:
        notes.append("the backend (backend/worker.py) is not installed: keyframe poses are not optimised globally")
    else:
        roles.append("backend")
    if cfg.tuning.mode != "off":
        oracle_net = cfg.model.checkpoint or demo.demo_checkpoint()
        if cfg.model.predictor == "oracle" and "tuner" not in overrides and oracle_net is None:
            notes.append("tuning is off: the oracle predictor has no network prompt to tune, and no --checkpoint "
                         "names a network whose prompt could be tuned")
        elif load_role("tuner", overrides) is None:
            notes.append("the tuner (tuner/worker.py) is not installed: running without prompt tuning")
        else:
            roles.append("tuner")
            if cfg.model.predictor == "oracle" and "tuner" not in overrides:
                notes.append(f"the tuner tunes the prompt of {Path(str(oracle_net)).name} on the oracle's maps; "
                             "the oracle tracker itself does not use the prompt")
    remote = set(cfg.runtime.remote_roles)
    if cfg.viewer.enabled and "viewer" not in remote:
        if load_role("viewer", overrides) is None:
            notes.append("the viewer (viewer/worker.py) is not installed: running headless")
        else:
            roles.append("viewer")
    roles = [r for r in roles if r not in remote]
    return roles, notes


def run(cfg: RunConfig) -> int:
    """Run the app; returns the exit code. User errors raise BadInput / ConfigError / OutputError / SourceError
    before anything starts (the CLI turns them into exit code 2)."""

    t_wall = time.perf_counter()
    fake_cuda.install_from_env()  # test-only (ipc/fake_cuda.py): ONLINE3R_FAKE_CUDA=1
    cfg.validate()
    check_bus(cfg)
    try:  # this machine's device, checked before anything starts (remote workers resolve and check their own)
        resolve_device(cfg.model.device)
    except DeviceError as exc:
        raise BadInput(str(exc)) from None
    resolved = resolve(cfg)
    out_dir = prepare_out_dir(cfg.output.out)
    if cfg.runtime.bus == "tcp" and not cfg.runtime.single_process:
        _probe_ports(cfg.runtime.bus_host, cfg.runtime.bus_port)
    log_file = out_dir / "run.log"
    restore_logging = setup_logging(log_file, level=cfg.log_level)
    try:
        return _run_logged(cfg, resolved, out_dir, log_file, t_wall)
    finally:
        restore_logging()


def _run_logged(cfg: RunConfig, resolved: Resolved, out_dir: Path, log_file: Path, t_wall: float) -> int:
    notes = resolved.notes
    for n in notes:  # once on the console (the log file gets it too; the console handler shows warnings only)
        log.info("%s", n)
        print(f"online3r: {n}", file=sys.stderr, flush=True)
    roles, role_notes = choose_roles(cfg)
    for n in role_notes:
        log.warning("%s", n)

    # the source, opened here for its length and its ground truth (the ingestion worker opens its own)
    live = cfg.source.live
    expected = None
    ground_truth = None
    if cfg.calibrated and cfg.source.camera is not None and cfg.source.calib is None:
        raise BadInput(_NO_INTRINSICS.format(what=f"camera {cfg.source.camera}"))
    if cfg.source.camera is None:
        try:
            probe = open_run_source(cfg.source)
            if cfg.calibrated and not getattr(probe, "has_intrinsics", True):
                probe.close()
                raise BadInput(_NO_INTRINSICS.format(what=cfg.source.video or cfg.source.dataset))
            expected = len(probe)
            ground_truth = probe.ground_truth()
            _check_truth_target(cfg, probe)
            probe.close()
        except SourceError:
            raise
        except TypeError:
            expected = None
    if cfg.model.predictor == "oracle" and cfg.source.camera is not None:
        raise BadInput("--predictor oracle needs a source with ground truth (a dataset), not a camera")
    if cfg.tuning.target == "ground_truth" and cfg.source.camera is not None:
        raise BadInput(f"{NO_TRUTH} (a camera has none)")

    runtime_dir = make_runtime_dir()
    keyframe_dir = (folder_buffer_dir(out_dir) if cfg.runtime.keyframe_buffer == "run-folder" else
                    default_buffer_dir())
    stop = StopFlag().install()
    outcome: Any = None
    code = EXIT_INTERNAL
    try:
        if cfg.runtime.single_process:
            outcome = run_single_process(cfg, roles=roles, keyframe_dir=str(keyframe_dir), stop=stop,
                                         expected_frames=expected)
        else:
            eps, bus_keys = open_bus(cfg, runtime_dir)
            try:
                outcome = run_multiprocess(cfg, roles=roles, endpoints=eps, keyframe_dir=keyframe_dir,
                                           log_file=log_file, stop=stop, expected_frames=expected, live=live,
                                           bus_keys=bus_keys, out_dir=out_dir)
            except TransportError as exc:
                raise BadInput(str(exc)) from exc
        code = outcome.exit_code
    finally:
        stop.restore()
        if outcome is not None:
            code = _finish(cfg, outcome, out_dir=out_dir, keyframe_dir=keyframe_dir, ground_truth=ground_truth,
                           t_wall=t_wall, roles=roles, notes=notes + role_notes, checkpoint=resolved.checkpoint)
        shutil.rmtree(keyframe_dir, ignore_errors=True)
        shutil.rmtree(runtime_dir, ignore_errors=True)
    if (out_dir / "summary.json").is_file():  # the outputs are written
        if should_keep(cfg, roles=roles, code=code):
            serve_final_map(cfg, out_dir=out_dir, port=live_port(outcome.info, cfg.viewer.port))
        print(look_again_line(out_dir), flush=True)
    return code


def _finish(cfg: RunConfig, outcome: Any, *, out_dir: Path, keyframe_dir: Path, ground_truth: Any,
            t_wall: float, roles: list[str], notes: list[str], checkpoint: CheckpointChoice | None) -> int:
    code, reason = outcome.exit_code, outcome.reason
    counts = frame_counts(outcome.recorder)
    sent, received = counts["frames_sent"], counts["frames_received"]
    if code == EXIT_OK and sent is not None and received is not None and sent != received:
        lost = (f"frames lost: ingestion sent {sent} frame(s), the tracker received {received}")
        if cfg.source.live:
            log.warning("%s", lost)
        else:  # a replay delivers every frame: a difference is a bug, never a silent loss
            log.error("%s; the outputs cover the frames received", lost)
            code, reason = EXIT_INTERNAL, lost
    extra = {
        "exit_code": code,
        "end_reason": reason,
        **counts,
        "mode": "single-process" if cfg.runtime.single_process else "multiprocess",
        "live": cfg.source.live,
        "roles": roles,
        "notes": notes,
        "predictor": cfg.model.predictor,
        "checkpoint": None if checkpoint is None else checkpoint.to_dict(),
        "tuning_mode": cfg.tuning.mode if ("tuner" in roles or "tuner" in cfg.runtime.remote_roles) else "off",
        "device": resolve_device(cfg.model.device),
        "host": platform.node(),
        "wall_seconds": round(time.perf_counter() - t_wall, 3),
        "worker_info": outcome.info,
        "memory": process_memory(outcome.recorder),
        "config": cfg.to_dict(),
    }
    try:
        summary = write_outputs(out_dir, outcome.recorder, keyframe_dir=str(keyframe_dir),
                                conf_threshold=cfg.output.conf_threshold, ground_truth=ground_truth, extra=extra,
                                keyframe_files=cfg.output.keyframe_files)
    except OSError as exc:
        log.error("writing the outputs to %s failed: %s", out_dir, exc)
        return EXIT_INTERNAL if code == EXIT_OK else code
    msg = (f"online3r: {summary['frames']} frames, {summary['keyframes']} keyframes, {summary['fps']:.2f} frames/s; "
           f"{reason}; outputs in {out_dir}")
    print(msg, flush=True)
    log.info("%s", msg)
    if "ate_rmse" in summary:
        line = (f"online3r: ATE RMSE {summary['ate_rmse']:.4f} m over {summary['ate_matched_frames']} frames "
                f"(ground-truth path length {summary['trajectory_length']:.3f} m)")
        print(line, flush=True)
        log.info("%s", line)
    if code == EXIT_BAD_INPUT:
        bad = [f["message"] for f in outcome.recorder.failures if f.get("bad_input")]
        if bad:
            print(f"online3r: error: {bad[0]}", file=sys.stderr)
    return code


def process_memory(rec: Any) -> dict[str, dict[str, float]]:
    """Peak memory per process of a run (``ipc.memory``): each worker's from its Finished summary, and this (the
    app's) process; in a single-process run ``app`` is the whole run."""
    out = {"app": MemoryProbe().report()}
    for role, summary in sorted(rec.finished.items()):
        if isinstance(summary, dict) and summary.get("memory"):
            out[role] = summary["memory"]
    return out


def frame_counts(rec: Any) -> dict[str, int | None]:
    """``frames_sent`` (by ingestion), ``frames_received`` (by the tracker) and ``frames_dropped`` (live mode) of a
    run, from the EndOfStream the tracker forwarded, else from the workers' Finished summaries (None: unknown)."""
    end = rec.end_of_stream
    ingest, tracker = rec.finished.get("ingest") or {}, rec.finished.get("tracker") or {}
    sent = end.n_frames if end is not None else ingest.get("sent")
    received = end.n_received if end is not None and end.n_received >= 0 else tracker.get("received")
    dropped = end.n_dropped if end is not None else ingest.get("dropped")
    return {"frames_sent": sent, "frames_received": received, "frames_dropped": dropped}


__all__ = ["BadInput", "OutputError", "Resolved", "choose_roles", "frame_counts", "resolve", "resolve_inputs", "run"]
