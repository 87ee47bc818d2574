"""Multiprocess orchestration: start the workers, handshake, monitor, stop, and collect the run's messages.

Sequence of a run (``run_multiprocess``):

1. bind the bus broker (a port in use is a bad-input error, exit 2) and create the keyframe-buffer directory;
2. spawn one process per role (``app.lifecycle.ROLE_MODULES``; roles whose module does not exist are skipped with a
   warning, except the tracker and ingestion); ingestion starts paused;
3. readiness handshake: publish ``Hello`` until every worker answered ``Ready`` (a worker that exits first, or
   ``startup_timeout_s``, ends the run); with ``viewer.wait_for_browser_s`` the app then waits for the viewer to
   report a browser (or that many seconds); then ``Control(paused=False)`` lets frames flow;
4. monitor: record bus messages, show progress, watch process sentinels and heartbeats. The tracker forwards
   ``EndOfStream`` on the bus at the end of the input. A dead tuner or viewer is a warning (tracking goes on with the
   last prompt to the end of the input, which then exits 1: a run in which a worker died never exits 0); a dead
   tracker, backend or ingestion stops the run with exit code 1; SIGINT / SIGTERM stop it with
   exit code 130. A pipeline that makes no progress (the tracker waiting for frames for ``stall_timeout_s`` while
   ingestion is blocked on a full queue, waits for the end acknowledgement, or has exited) is a stall: the app logs
   which process waits for what (the heartbeats' ``busy``) and stops the run with exit code 1;
5. stop: ``Shutdown`` (``drain=True`` at the normal end, so the backend finishes its queue), wait for each worker's
   ``Finished`` and exit (``stop_timeout_s``), then terminate whatever is left. A worker that died or reported a
   fatal error meanwhile (a backend failing while it drains) turns an exit code 0 into 1.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.bus import remote_command
from app.config import RunConfig
from app.lifecycle import (
    ESSENTIAL_ROLES,
    EXIT_BAD_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    StopFlag,
    module_for,
    worker_main,
)
from app.progress import Progress
from app.recorder import RunRecorder
from app.telemetry import Telemetry
from app.weights import load_shared, network_users
from ipc import fake_cuda
from ipc.bus_keys import BusKeys
from ipc.schema import (
    BUSY_BLOCKED,
    BUSY_WAITING_FOR_END_ACK,
    BUSY_WAITING_FOR_FRAMES,
    Control,
    EndOfStream,
    Finished,
    Heartbeat,
    Hello,
    Ready,
    Shutdown,
    TrackingState,
    WorkerError,
    busy_state,
)
from ipc.transport import Broker, BusClient, Endpoints
from ipc.worker_link import WorkerSpec

log = logging.getLogger("online3r.app")


@dataclass
class Worker:
    """One spawned worker process as the app sees it."""

    role: str
    """Role name."""
    process: Any
    """The ``multiprocessing`` process (None for a remote worker)."""
    ready: bool = False
    """Answered the handshake."""
    finished: bool = False
    """Sent Finished."""
    last_heard: float = field(default_factory=time.monotonic)
    """monotonic time of the last message from it."""
    dead_reported: bool = False
    """Its death was handled."""
    busy: str = ""
    """``busy`` of its newest Heartbeat (what it does; ``ipc.schema.BUSY_*``)."""
    busy_since: float = field(default_factory=time.monotonic)
    """monotonic time its heartbeats first reported the current state (:func:`ipc.schema.busy_state` of ``busy``)."""
    last_beat: float = 0.0
    """monotonic time of its newest Heartbeat (0: none yet)."""
    died: bool = False
    """It died (a non-zero exit, or a remote worker that went silent): the run cannot exit 0."""


@dataclass
class RunOutcome:
    """How a run ended."""

    exit_code: int
    """Process exit code (see ``app.lifecycle``)."""
    reason: str
    """One line: why the run ended."""
    recorder: RunRecorder
    """Everything recorded."""
    info: dict[str, Any] = field(default_factory=dict)
    """Facts from the workers' Ready messages by role (viewer URL, device, ...)."""


def run_multiprocess(cfg: RunConfig, *, roles: list[str], endpoints: Endpoints, keyframe_dir: Path, log_file: Path,
                     stop: StopFlag, expected_frames: int | None, live: bool,
                     bus_keys: BusKeys | None = None, out_dir: Path | None = None) -> RunOutcome:
    """Run ``roles`` as processes on ``endpoints`` until the input ends, a stop is requested, or a worker fails.

    ``cfg`` is the run's config tree (given to every worker in its ``WorkerSpec``). ``bus_keys``: a CURVE tcp bus
    (the broker's keys; ``endpoints.curve`` holds the local client pair the app and its workers connect with).
    ``out_dir``: the run's output folder, where ``output.telemetry_every`` writes ``telemetry.jsonl``. Raises
    ``ipc.transport.TransportError`` when the bus cannot be bound (the caller turns that into exit code 2).
    """
    rt = cfg.runtime
    overrides = rt.worker_modules
    run_id = uuid.uuid4().hex[:12]
    broker = Broker(endpoints, server_keys=None if bus_keys is None else bus_keys.server)
    bus = BusClient(endpoints)
    rec = RunRecorder()
    workers: dict[str, Worker] = {}
    ctx = _context([module_for(r, overrides) for r in roles])
    info: dict[str, Any] = {}
    # one copy of the network for the tracker, the backend and the tuner, held here until they have ended (CPU shared
    # memory or CUDA IPC: the workers map the app's buffer)
    weights = load_shared(cfg, roles, across_processes=True)
    users = network_users(cfg, roles) if weights is not None else []
    try:
        for role in roles:
            spec = WorkerSpec(role=role, run_id=run_id, endpoints=endpoints, keyframe_dir=str(keyframe_dir),
                              config=cfg, heartbeat_s=rt.heartbeat_s,
                              handshake_timeout_s=rt.startup_timeout_s, log_file=str(log_file),
                              log_level=cfg.log_level, fake_cuda=fake_cuda.installed(),
                              weights=weights if role in users else None)

            proc = ctx.Process(target=worker_main, args=(module_for(role, overrides), spec), name=f"online3r-{role}",
                               daemon=False)
            proc.start()
            workers[role] = Worker(role, proc)
        for role in rt.remote_roles:
            workers[role] = Worker(role, None)
            print(f"online3r: waiting for the remote {role}: on its machine run  "
                  f"{remote_command(role, endpoints, bus_keys)}", flush=True)
        outcome = _handshake(bus, workers, run_id, rec, stop, timeout_s=rt.startup_timeout_s, info=info,
                             config=cfg.to_dict() if rt.remote_roles else {})
        wait_s = cfg.viewer.wait_for_browser_s
        if outcome is None and wait_s > 0 and "viewer" in workers:
            outcome = _wait_for_browser(bus, workers, rec, stop, timeout_s=wait_s)
        if outcome is None:
            bus.publish(Control(paused=False))
            telemetry = Telemetry(out_dir if out_dir is not None else Path(cfg.output.out or "."),
                                  every=cfg.output.telemetry_every if out_dir is not None else 0,
                                  keyframe_dir=keyframe_dir)
            outcome = _monitor(bus, workers, rec, stop, cfg, expected_frames=expected_frames, live=live,
                               telemetry=telemetry)
        _stop(bus, workers, rec, drain=outcome[0] == EXIT_OK, reason=outcome[1],
              timeout_s=rt.stop_timeout_s)
        code, reason = outcome
        failed = _failed(workers, rec)
        if code == EXIT_OK and failed:  # a worker that died (even while draining at the end) fails the run
            log.error("%s; the run's exit code is %d", failed, EXIT_INTERNAL)
            code, reason = EXIT_INTERNAL, failed
        return RunOutcome(code, reason, rec, info)
    finally:
        for w in workers.values():
            if w.process is None:
                continue
            if w.process.is_alive():
                w.process.kill()
            w.process.join(timeout=5)
        bus.close()
        broker.close()
        del weights  # only now: the workers' parameters were views of it


def _context(modules: list[str]) -> Any:
    """``forkserver`` processes (safe with threads and CUDA, like spawn, but each worker is forked from a server
    that imported torch and the worker modules once, so start-up does not pay those imports per process). The
    server ignores SIGTERM (``app.forkserver_signals``)."""
    try:
        ctx = mp.get_context("forkserver")
    except ValueError:  # platforms without fork
        return mp.get_context("spawn")
    ctx.set_forkserver_preload(["app.forkserver_signals", "torch", "numpy", "cv2", "zmq", "app.lifecycle",
                                *modules])
    return ctx


def _note(rec: RunRecorder, workers: dict[str, Worker], msg: Any) -> None:
    role = getattr(msg, "role", None)
    if role in workers:
        w = workers[role]
        w.last_heard = time.monotonic()
        if isinstance(msg, Finished):
            w.finished = True
        elif isinstance(msg, Heartbeat):
            if busy_state(msg.busy) != busy_state(w.busy) or not w.last_beat:
                w.busy_since = w.last_heard
            w.busy, w.last_beat = msg.busy, w.last_heard
    if not isinstance(msg, Heartbeat):
        rec.handle(msg)


def _fatal_error(msg: Any) -> tuple[int, str] | None:
    if isinstance(msg, WorkerError):
        if msg.bad_input:
            log.error("%s", msg.message)
            return EXIT_BAD_INPUT, msg.message
        if msg.fatal and msg.role in ESSENTIAL_ROLES:
            log.error("%s", msg.message)
            return EXIT_INTERNAL, msg.message
        log.warning("%s: %s", msg.role, msg.message)
    return None


def _dead(workers: dict[str, Worker], rec: RunRecorder) -> tuple[int, str] | None:
    """Check process sentinels; returns an outcome when an essential worker died."""
    for w in workers.values():
        if w.process is None or w.dead_reported:
            continue
        code = w.process.exitcode
        if code is None:
            continue
        w.dead_reported = True
        if w.finished and code == 0:
            continue
        if w.role == "ingest" and code == 0:
            continue  # it sends EndOfStream on the frame pipe, then exits
        w.died = True
        what = f"the {w.role} process died (exit code {code})"
        if w.role in ESSENTIAL_ROLES:
            if code == EXIT_BAD_INPUT:
                rec.note_failure(w.role, what, fatal=True)
                return EXIT_BAD_INPUT, what
            log.error("%s; stopping the run and writing the outputs so far", what)
            rec.note_failure(w.role, what, fatal=True)
            return EXIT_INTERNAL, what
        if w.role == "tuner":
            log.warning("%s; tracking goes on with the last prompt", what)
        else:
            log.warning("%s; the run goes on without it", what)
        rec.note_failure(w.role, what, fatal=False)
    return None


def _failed(workers: dict[str, Worker], rec: RunRecorder) -> str | None:
    """Why the run failed although it reached its end, or None: a worker died (a non-zero exit the app did not
    cause by terminating it at the stop deadline, noticed now or during the run) or reported a fatal error."""
    while _dead(workers, rec) is not None:  # deaths during the stop (the backend failing while draining)
        pass
    died = [f"the {w.role} process died" + ("" if w.process is None else f" (exit code {w.process.exitcode})")
            for w in workers.values() if w.died]
    fatal = [f"{f['role']}: {f['message']}" for f in rec.failures if f.get("fatal") and f["role"] in workers]
    return "; ".join(died + fatal) or None


def _handshake(bus: BusClient, workers: dict[str, Worker], run_id: str, rec: RunRecorder, stop: StopFlag, *,
               timeout_s: float, info: dict[str, Any], config: dict) -> tuple[int, str] | None:
    deadline = time.monotonic() + timeout_s
    last_hello = 0.0
    while not all(w.ready or w.dead_reported for w in workers.values()):
        if stop.requested:
            return EXIT_INTERRUPTED, f"interrupted ({stop.signal_name}) during start-up"
        now = time.monotonic()
        if now > deadline:
            missing = [r for r, w in workers.items() if not w.ready]
            return EXIT_INTERNAL, f"workers not ready after {timeout_s:.0f} s: {', '.join(missing)}"
        if now - last_hello > 0.1:
            bus.publish(Hello(run_id=run_id, config=config))
            last_hello = now
        msg = bus.recv(0.05)
        if isinstance(msg, Ready) and msg.run_id == run_id and msg.role in workers:
            if workers[msg.role].ready:
                continue  # a repeated answer to a repeated Hello
            workers[msg.role].ready = True
            info[msg.role] = dict(msg.info)
            log.info("%s ready (pid %d)", msg.role, msg.pid)
            if msg.info.get("url"):
                print(f"online3r: viewer at {msg.info['url']}", flush=True)
            msg = None  # handled here, not recorded
        out = _note_and_check(msg, workers, rec)
        if out is not None:
            return out
    return None


def _note_and_check(msg: Any, workers: dict[str, Worker], rec: RunRecorder) -> tuple[int, str] | None:
    """Record ``msg`` (None: nothing came) and return an (exit code, reason) when it or a dead worker ends the run."""
    if msg is not None:
        _note(rec, workers, msg)
        bad = _fatal_error(msg)
        if bad is not None:
            return bad
    return _dead(workers, rec)


def _wait_for_browser(bus: BusClient, workers: dict[str, Worker], rec: RunRecorder, stop: StopFlag, *,
                      timeout_s: float) -> tuple[int, str] | None:
    """Hold the start until the viewer reports a browser (its ``Control(paused=False)``) or ``timeout_s`` passes.

    Returns None to go on, or an (exit code, reason) pair when the run must end (interrupt, a dead worker)."""
    print(f"online3r: waiting up to {timeout_s:.0f} s for a browser to open the viewer (--viewer-wait)", flush=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stop.requested:
            return EXIT_INTERRUPTED, f"interrupted ({stop.signal_name}) while waiting for a browser"
        msg = bus.recv(0.05)
        if isinstance(msg, Control) and msg.paused is False:
            log.info("a browser opened the viewer: starting")
            return None
        out = _note_and_check(msg, workers, rec)
        if out is not None:
            return out
    print("online3r: no browser came; starting anyway", flush=True)
    return None


def _monitor(bus: BusClient, workers: dict[str, Worker], rec: RunRecorder, stop: StopFlag, cfg: RunConfig, *,
             expected_frames: int | None, live: bool, telemetry: Telemetry | None = None) -> tuple[int, str]:
    timeout = cfg.runtime.worker_timeout_s
    stall_s = cfg.runtime.stall_timeout_s
    beat_s = cfg.runtime.heartbeat_s
    progress = Progress(total=expected_frames, live=live)
    try:
        last_check = 0.0
        while True:
            if stop.requested:
                return EXIT_INTERRUPTED, f"interrupted ({stop.signal_name})"
            msg = bus.recv(0.05)
            while msg is not None:
                _note(rec, workers, msg)
                if telemetry is not None:
                    telemetry.handle(msg)
                if isinstance(msg, TrackingState):
                    progress.update(msg)
                elif isinstance(msg, EndOfStream):
                    progress.close()
                    if telemetry is not None and telemetry.frames % max(telemetry.every, 1):
                        telemetry.write()  # the last frames' line
                    if msg.n_dropped:
                        log.warning("live mode: %d frame(s) dropped because the tracker lagged", msg.n_dropped)
                    if msg.error:
                        log.warning("%s", msg.error)
                    return EXIT_OK, "end of input" + (f" ({msg.error})" if msg.error else "")
                bad = _fatal_error(msg)
                if bad is not None:
                    return bad
                msg = bus.recv(0.0)
            now = time.monotonic()
            if now - last_check > 0.1:
                last_check = now
                out = _dead(workers, rec)
                if out is not None:
                    return out
                stalled = _stalled(workers, now=now, stall_s=stall_s, beat_s=beat_s)
                if stalled is not None:
                    log.error("%s; stopping the run and writing the outputs so far", stalled)
                    for w in workers.values():
                        log.error("  %s: %s", w.role, _doing(w, now))
                    rec.note_failure("pipeline", stalled, fatal=True)
                    return EXIT_INTERNAL, stalled
                for w in workers.values():
                    if w.dead_reported or w.finished or now - w.last_heard <= timeout:
                        continue
                    if w.process is not None and w.process.exitcode is None:
                        log.error("the %s process sent nothing for %.0f s; killing it", w.role, timeout)
                        w.process.kill()
                        w.process.join(5)
                        out = _dead(workers, rec)
                        if out is not None:
                            return out
                    elif w.process is None:  # remote: only heartbeats tell
                        w.dead_reported = w.died = True
                        what = f"the remote {w.role} sent nothing for {timeout:.0f} s; going on without it"
                        log.warning("%s", what)
                        rec.note_failure(w.role, what, fatal=False)
    finally:
        progress.close()


def _stalled(workers: dict[str, Worker], *, now: float, stall_s: float, beat_s: float) -> str | None:
    """Why the pipeline is stuck, or None: the tracker, alive and heartbeating, has been waiting for frames for
    ``stall_s`` while ingestion cannot give it any (it has exited, or for as long it has been blocked on a full
    queue or waiting for the end acknowledgement: both mean frames are in flight that the tracker never gets).
    A paused or reading ingestion is not a stall, nor a silent tracker (the worker timeout handles that)."""
    tr, ing = workers.get("tracker"), workers.get("ingest")
    if tr is None or ing is None or tr.dead_reported or tr.finished:
        return None
    if busy_state(tr.busy) != BUSY_WAITING_FOR_FRAMES or now - tr.busy_since < stall_s:
        return None
    if now - tr.last_beat > max(4 * beat_s, 2.0):
        return None
    exited = ing.process is not None and ing.process.exitcode is not None
    if exited:
        waits = f"ingestion has exited (code {ing.process.exitcode}) without the tracker seeing the end of the stream"
    elif busy_state(ing.busy) in (BUSY_BLOCKED, BUSY_WAITING_FOR_END_ACK) and now - ing.busy_since >= stall_s:
        waits = f"ingestion is {ing.busy}"
    else:
        return None
    return (f"the pipeline stalled: for {now - tr.busy_since:.0f} s the tracker has been {tr.busy} while {waits}; "
            "nothing reaches the tracker")


def _doing(w: Worker, now: float) -> str:
    """One line for the log: what a worker last said it was doing."""
    if w.process is not None and w.process.exitcode is not None:
        return f"exited (code {w.process.exitcode})"
    if not w.last_beat:
        return "no heartbeat yet"
    return f"{w.busy or 'busy'} (for {now - w.busy_since:.0f} s; last heartbeat {now - w.last_beat:.1f} s ago)"


DRAIN_CUT_S = 10.0
"""Seconds before the stop deadline at which workers still draining their queue (the backend behind the tracker)
are told to stop draining (``Shutdown(drain=False)``): they finish the step they are in, report their summary and
exit instead of being terminated with their summary lost."""


def _stop(bus: BusClient, workers: dict[str, Worker], rec: RunRecorder, *, drain: bool, reason: str,
          timeout_s: float) -> None:
    bus.publish(Shutdown(reason=reason, drain=drain))
    deadline = time.monotonic() + timeout_s
    cut_at = deadline - min(DRAIN_CUT_S, timeout_s / 2)
    last = 0.0
    while time.monotonic() < deadline:
        pending = [w for w in workers.values() if not w.finished and not w.dead_reported
                   and (w.process is None or w.process.exitcode is None)]
        if not pending:
            break
        if drain and time.monotonic() >= cut_at:
            log.warning("%s still draining after %.0f s; asking it to stop after its current step",
                        ", ".join(w.role for w in pending), timeout_s - (deadline - time.monotonic()))
            drain, last = False, 0.0
        if time.monotonic() - last > 1.0:  # repeat: a worker still in its handshake may have missed it
            bus.publish(Shutdown(reason=reason, drain=drain))
            last = time.monotonic()
        msg = bus.recv(0.05)
        if msg is not None:
            _note(rec, workers, msg)
            if isinstance(msg, WorkerError):
                _fatal_error(msg)
    for m in bus.drain():
        _note(rec, workers, m)
    for w in workers.values():
        if w.process is None:
            continue
        w.process.join(timeout=max(0.0, min(5.0, deadline - time.monotonic())) if w.finished else 0.5)
        if w.process.is_alive():
            w.dead_reported = True  # terminated by the app: its exit code is not a death
            log.warning("%s did not stop within %.0f s; terminating it", w.role, timeout_s)
            w.process.terminate()
            w.process.join(3)
            if w.process.is_alive():
                w.process.kill()
    for m in bus.drain():
        _note(rec, workers, m)


__all__ = ["RunOutcome", "run_multiprocess"]
