"""Process lifecycle pieces shared by both run modes: exit codes, logging, signals, worker modules, the child entry.

Exit codes (``online3r-app``, ``online3r-bench``): ``0`` ok; ``1`` internal error (a bug, the tracker / backend /
ingestion died, the pipeline stalled, or a replay lost frames; a tuner or viewer that died lets the run go on to
its end, which then exits 1 too); ``2`` bad input (missing file, bad checkpoint,
unwritable ``--out``, port in use, bad flag); ``130`` interrupted (Ctrl-C or SIGTERM; the outputs are still written).
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing.util
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ipc.config import RuntimeConfig

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

ROLE_MODULES = {
    "ingest": "frontend.ingest",
    "tracker": "frontend.worker",
    "backend": "backend.worker",
    "tuner": "tuner.worker",
    "viewer": "viewer.worker",
}
"""Module of each worker role; it defines ``run_worker(spec) -> int`` and (for single-process mode) ``make_node``."""

ESSENTIAL_ROLES = ("ingest", "tracker", "backend")
"""Roles whose death stops the run (exit 1). The tuner and the viewer may die: the run goes on with a warning."""


class BadInput(ValueError):
    """A user error found by the app (exit 2)."""


def setup_logging(log_file: Path | None, *, level: str = "INFO", console: bool = True):
    """Log to ``log_file`` (appending; every process of the run shares it) and, with ``console``, to stderr.

    Returns a function that closes these handlers and puts the previous logging set-up back (a run inside a
    longer-lived process, such as online3r-bench or a test, leaves logging as it found it).
    """
    root = logging.getLogger()
    old_handlers, old_level = list(root.handlers), root.level
    for h in old_handlers:
        root.removeHandler(h)
    root.setLevel(level.upper())
    fmt = logging.Formatter("%(asctime)s %(processName)s %(name)s %(levelname)s: %(message)s")
    if log_file is not None:
        fh = logging.FileHandler(log_file, mode="a")
        fh.setFormatter(fmt)
        root.addHandler(fh)
    if console:
        sh = logging.StreamHandler(sys.stderr)
        sh.setFormatter(logging.Formatter("online3r: %(levelname)s: %(message)s"))
        sh.setLevel(max(logging.getLevelName(level.upper()), logging.WARNING))
        root.addHandler(sh)
    for noisy in ("matplotlib", "PIL", "websockets", "asyncio"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    mine = list(root.handlers)

    def restore() -> None:
        for h in mine:
            root.removeHandler(h)
            h.close()
        for h in old_handlers:
            root.addHandler(h)
        root.setLevel(old_level)

    return restore


def module_for(role: str, overrides: dict[str, str] | None = None) -> str:
    """Module name of ``role`` (``RuntimeConfig.worker_modules`` may override it)."""
    return (overrides or {}).get(role, ROLE_MODULES[role])


def load_role(role: str, overrides: dict[str, str] | None = None) -> Any | None:
    """Import the module of ``role``; None when it does not exist (yet)."""
    name = module_for(role, overrides)
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name and (name == exc.name or name.startswith(exc.name + ".")):
            return None
        raise


def set_worker_threads(role: str, runtime: RuntimeConfig, *, single_process: bool = False) -> int:
    """Set this process's torch CPU thread count for ``role`` from the run's runtime section
    (``runtime.<role>_threads``, ``ipc.config.RuntimeConfig``) and return it. Called once at worker start, before any
    torch work."""
    n = runtime.threads_for(role, single_process=single_process)
    import torch  # lazy: the workers' entry module stays torch-free until a worker starts

    torch.set_num_threads(n)
    return n


def set_worker_nice(role: str, runtime: RuntimeConfig) -> int:
    """Lower this process's CPU priority by ``runtime.<role>_nice`` (``ipc.config.RuntimeConfig``; 0 leaves it
    unchanged) and return the resulting niceness. Called once at worker start, in the worker's own process."""
    inc = runtime.nice_for(role)
    return os.nice(inc) if inc else os.nice(0)


def set_worker_sched(role: str, runtime: RuntimeConfig) -> str:
    """Put this process in the scheduling class ``runtime.tuner_sched`` asks for the tuner (``idle``: Linux
    ``SCHED_IDLE``; where that is missing or refused, niceness 19 with a one-line warning) and return the class it
    runs in (``ipc.worker_link.sched_policy``). Other roles, and ``normal``, are left as they are. Called once at
    worker start, after :func:`set_worker_nice`."""
    from ipc.worker_link import sched_policy  # lazy: brings zmq, kept out of the CLI's imports (as in worker_main)

    if role == "tuner" and runtime.tuner_sched == "idle":
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (AttributeError, OSError) as exc:  # not Linux, or refused
            logging.getLogger(f"online3r.{role}").warning(
                "%s: SCHED_IDLE is not available here (%s); running at niceness 19 instead", role,
                type(exc).__name__)
            os.nice(max(0, 19 - os.nice(0)))
    return sched_policy()


def worker_main(module_name: str, spec: Any) -> None:
    """Entry point of every spawned worker process: logging, signals, torch threads, then ``module.run_worker(spec)``.

    SIGINT is ignored (Ctrl-C reaches the whole process group; the app coordinates the stop with a Shutdown
    message); SIGTERM waits briefly for that Shutdown too (``ipc.worker_link.SigtermGrace``), so SIGTERM sent to
    the whole group stops the run as cleanly as Ctrl-C, while SIGTERM to one worker still ends it.
    """
    from ipc import fake_cuda  # lazy: brings torch, kept out of the CLI's imports (as below)
    from ipc.worker_link import SIGTERM_GRACE  # lazy: brings zmq, kept out of the CLI's imports (as below)

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    SIGTERM_GRACE.install(grace_s=2.0)
    setup_logging(Path(spec.log_file) if spec.log_file else None, level=spec.log_level, console=True)
    log = logging.getLogger(f"online3r.{spec.role}")
    fake_cuda.install_from_env(force=bool(getattr(spec, "fake_cuda", False)))  # test-only; see ipc/fake_cuda.py
    threads = set_worker_threads(spec.role, spec.config.runtime)
    niceness = set_worker_nice(spec.role, spec.config.runtime)
    policy = set_worker_sched(spec.role, spec.config.runtime)
    log.debug("%s: %d torch threads, niceness %d, scheduling class %s", spec.role, threads, niceness, policy)
    try:
        module = importlib.import_module(module_name)
        code = int(module.run_worker(spec) or 0)
    except SystemExit:
        raise
    except BaseException:
        log.exception("%s worker crashed", spec.role)
        code = EXIT_INTERNAL
    # Deliver what is still queued (Finished included), then leave at once: interpreter finalisation of the
    # native libraries' threads can take seconds, which would hold up the app's stop for nothing.
    import zmq

    t0 = time.monotonic()
    zmq.Context.instance().destroy(linger=2000)
    # os._exit skips what multiprocessing does when a process's target returns (Process._bootstrap): running its
    # exit finalizers, which unlink the named semaphores this process created. A worker forked by the fork server
    # has forkserver as its default context, so a library's lock made here is a named semaphore: tqdm's process
    # lock, created by the first progress bar (torch inductor shows one while it compiles the matching kernels).
    # Left registered, the resource tracker unlinks it after the run and warns "leaked semaphore objects". Only the
    # finalizers of priority >= 0 (the semaphores' is 0): no joining of child processes, unlike _exit_function.
    multiprocessing.util._run_finalizers(0)
    log.debug("%s: sockets closed in %.2f s; exiting with %d", spec.role, time.monotonic() - t0, code)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@dataclass
class StopFlag:
    """Set by SIGINT / SIGTERM handlers; the run loops poll it."""

    requested: bool = False
    """True once a stop was asked for."""
    signal_name: str = ""
    """Which signal asked."""
    _old: dict = field(default_factory=dict)

    def install(self) -> StopFlag:
        """Install the handlers (a second Ctrl-C raises KeyboardInterrupt to force the stop)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        self.signal_name = signal.Signals(signum).name

    def restore(self) -> None:
        """Put the previous handlers back."""
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()
