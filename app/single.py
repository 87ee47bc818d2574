"""``--single-process``: the same components in one process, driven deterministically (tests, benchmarks).

Every role module provides ``make_node(spec) -> Node`` (``ipc.worker_link.Node``); the tracker's node also has
``handle_frame``. Per frame: ingestion yields the frame, the tracker handles it, and each published message is
delivered, in publication order, to the nodes subscribed to its type (the order of nodes is fixed: tracker, tuner,
backend, viewer; a node receives its own messages, as on the bus); then every node's ``step`` runs until all of them
return nothing (bounded by ``max_settle_steps``), so the tuner's step and the backend's solve for a new keyframe
finish before the next frame. The tuner steps before the backend, so the backend decodes the new keyframe's edges
with the prompt version tuned on it, the version the tracker swaps in for the next frame. The result does not
depend on timing, unlike the multiprocess run, which overlaps the same work.

It does not use the evaluations' tracking loop (``frontend.loop.track_frames``, a bare ``Tracker``): its per-frame
step is the tracker *node* and keyframes reach the backend and the tuner as messages, so that this run exercises
the very objects the multiprocess run uses.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterable
from typing import Any

from app.config import RunConfig
from app.lifecycle import EXIT_INTERRUPTED, EXIT_OK, BadInput, StopFlag, load_role, set_worker_threads
from app.progress import Progress
from app.recorder import RunRecorder
from app.runtime import RunOutcome
from app.weights import load_shared, network_users
from frontend.ingest import Ingestor, ingest_report, open_run_source, wants_ground_truth
from ipc.memory import MemoryProbe
from ipc.schema import EndOfStream, FrameMsg, Message, Shutdown, TrackingState
from ipc.transport import Endpoints
from ipc.worker_link import WorkerSpec, process_info

log = logging.getLogger("online3r.app")


class Router:
    """Delivers messages to subscribed nodes until no message is left; records every message."""

    def __init__(self, nodes: list[Any], rec: RunRecorder, progress: Progress | None = None) -> None:
        self.nodes = nodes
        self.rec = rec
        self.progress = progress

    def route(self, msgs: Iterable[Message]) -> None:
        """Deliver ``msgs`` and everything they cause."""
        queue = deque(msgs)
        while queue:
            m = queue.popleft()
            self.rec.handle(m)
            if isinstance(m, TrackingState) and self.progress is not None:
                self.progress.update(m)
            for node in self.nodes:
                if isinstance(m, (*node.SUBSCRIBE, Shutdown)):
                    queue.extend(node.handle(m))

    def settle(self, *, max_steps: int) -> int:
        """Run ``step`` on every node until all are idle; returns the number of steps that did work."""
        worked = 0
        for _ in range(max_steps):
            any_work = False
            for node in self.nodes:
                out = node.step()
                if out:
                    any_work = True
                    worked += 1
                    self.route(out)
            if not any_work:
                return worked
        log.warning("single-process: components still busy after %d steps; continuing", max_steps)
        return worked


def run_single_process(cfg: RunConfig, *, roles: list[str], keyframe_dir: str, stop: StopFlag,
                       expected_frames: int | None, max_settle_steps: int = 10000) -> RunOutcome:
    """Run ``roles`` in this process; same outcome semantics as ``app.runtime.run_multiprocess``."""
    set_worker_threads("tracker", cfg.runtime, single_process=True)  # one process, components in turn: every core
    overrides = cfg.runtime.worker_modules
    rec = RunRecorder()
    placeholder = Endpoints("inproc://unused-in", "inproc://unused-out", "inproc://unused-frames")
    nodes: list[Any] = []
    info: dict[str, Any] = {}
    weights = load_shared(cfg, roles, across_processes=False)  # one network module for the tracker, backend, tuner
    users = network_users(cfg, roles) if weights is not None else []
    for role in ("tracker", "tuner", "backend", "viewer"):
        if role not in roles:
            continue
        module = load_role(role, overrides)
        if module is None or not hasattr(module, "make_node"):
            log.warning("single-process mode: the %s has no make_node(); running without it", role)
            rec.note_failure(role, f"{role} not available in single-process mode", fatal=False)
            continue
        spec = WorkerSpec(role=role, run_id="single", endpoints=placeholder, keyframe_dir=keyframe_dir, config=cfg,
                          log_level=cfg.log_level, weights=weights if role in users else None)
        try:
            node = module.make_node(spec)
        except ValueError as exc:  # project errors for bad input are ValueErrors
            raise BadInput(f"{role}: {exc}") from exc
        except Exception as exc:
            if type(exc).__name__ == "CheckpointError":  # model.errors.CheckpointError: a bad checkpoint file
                raise BadInput(str(exc)) from exc
            raise
        info[role] = {**process_info(spec), **(getattr(node, "info", {}) or {})}
        if info[role].get("url"):
            print(f"online3r: viewer at {info[role]['url']}", flush=True)
        nodes.append(node)
    tracker = nodes[0]
    progress = Progress(total=expected_frames, live=False)
    router = Router(nodes, rec, progress)
    source = open_run_source(cfg.source)
    info["ingest"] = {**process_info(WorkerSpec(role="ingest", run_id="single", endpoints=placeholder,
                                                log_level=cfg.log_level)), "config": ingest_report(cfg)}
    ing = Ingestor(source, image_size=int(cfg.model.image_size), with_ground_truth=wants_ground_truth(cfg))
    code, reason = EXIT_OK, "end of input"
    memory = MemoryProbe()  # gives freed heap memory back every few seconds (ipc.memory)
    try:
        for msg in ing.messages():
            memory.release_if_due()
            if stop.requested:
                code, reason = EXIT_INTERRUPTED, f"interrupted ({stop.signal_name})"
                break
            if isinstance(msg, FrameMsg):
                ing.stats.sent += 1
            router.route(tracker.handle_frame(msg))
            router.settle(max_steps=max_settle_steps)
            if isinstance(msg, EndOfStream):
                if msg.error:
                    log.warning("%s", msg.error)
                    reason += f" ({msg.error})"
                break
            assert isinstance(msg, FrameMsg)
    except KeyboardInterrupt:
        code, reason = EXIT_INTERRUPTED, "interrupted (SIGINT)"
    finally:
        progress.close()
        close = getattr(source, "close", None)
        if close is not None:
            close()
    try:
        router.route([Shutdown(reason=reason, drain=code == EXIT_OK)])
        if code == EXIT_OK:
            router.settle(max_steps=max_settle_steps)
    finally:
        for node in nodes:
            try:
                rec.finished[node.ROLE] = node.summary()
            finally:
                node.close()
        rec.finished["ingest"] = {"sent": ing.stats.sent, "read_s": ing.stats.read_s,
                                  "resize_s": ing.stats.resize_s, "error": ing.stats.error, "camera": ing.camera}
    return RunOutcome(code, reason, rec, info)
