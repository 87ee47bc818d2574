"""Where ``online3r-bench`` runs the jobs of a table: one after the other in this process, or as Ray tasks.

A table is a list of :class:`BenchJob` (one per sequence and mode). An executor runs each job through the bench's
job function (``app.bench.run_job``: one app run, its summary and scores as a table row) and hands every row to a
callback as it arrives, which rewrites ``results.json`` / ``results.md``:

* :class:`SequentialExecutor` (the default): the jobs in table order, in this process, once each.
* :class:`RayExecutor` (``online3r-bench ... --ray ADDRESS``): every job is a Ray task with the resources it needs
  (``--ray-cpus-per-task``, ``--ray-gpus-per-task``), on whichever node of the cluster has them free. A job that
  needs another job's result (``second`` starts from the prompt its sequence's ``full`` run saved) takes that
  task's result as its argument, so Ray starts it when the ``full`` row is done. A task whose worker or node dies is
  run again once by Ray (``max_retries=1``); a run that raises or ends with a non-zero exit code is run again once
  in its task; after that the row is reported as failed and the table goes on. Ctrl-C cancels the outstanding tasks.
  ``local`` starts a Ray instance on this machine (every core, no dashboard, a 100 MiB object store, listening on
  127.0.0.1 only: :func:`loopback_only`; Ray
  authenticates every connection with its token, ``~/.ray/auth_token``) for the time of the table; any other
  address joins an existing cluster (``ray://HOST:10001`` through the Ray client, ``HOST:6379`` from a node of the
  cluster; ``docs/cluster.md``).

Ray is the optional ``cluster`` extra (``pip install -e .[cluster]``); this module imports it only when a Ray
executor is made (:func:`import_ray`).

Every row records ``node`` (the host name of the machine that ran it) and ``attempts``; Ray rows also ``node_id``.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

from app.lifecycle import EXIT_INTERNAL, BadInput

RAY_INSTALL = "pip install -e .[cluster]"
"""How to install the optional Ray dependency (the ``cluster`` extra)."""
LOCAL_OBJECT_STORE_BYTES = 100 * 2**20
"""Object store of a ``--ray local`` instance: rows and prompts are small; Ray's minimum is 75 MiB."""
RAY_ATTEMPTS = 2
"""Runs of one job in its Ray task: the first and one retry after an exception or a non-zero exit code."""
FAULT_ENV = "ONLINE3R_BENCH_FAULTS"
"""Test-only fault hook (``tests/app/test_bench_ray.py``), not a user option: a folder. When it holds a file named
``SEQUENCE.MODE`` (``SEQUENCE`` for a row without a mode), each attempt of that job takes the file's first line
away and does what it says before it runs: ``raise`` raises an exception (a failed run), ``crash`` ends the process
at once (a dead Ray worker: Ray runs the task again); no line left: the job runs. The variable is read where the
job runs: for Ray, in the environment the Ray instance was started with."""


@dataclass(frozen=True)
class BenchJob:
    """One row of a table: one app run of one sequence in one mode."""

    sequence: str
    """Sequence name (the table's)."""
    mode: str | None
    """The ``--modes`` row (``off`` .. ``second``), or None for a table without ``--modes``."""
    config: dict[str, Any]
    """The run config as plain data (``RunConfig.to_dict()``), dataset, output folder and mode set."""
    dataset: str
    """Absolute path of the sequence, read where the job runs."""
    out: str
    """Absolute path of the run folder, written where the job runs."""
    geometry: bool
    """Score ``map.ply`` against the sequence's ground truth (Acc / Comp / Chamfer)."""
    needs: tuple[str, str | None] | None = None
    """Key of the job whose row this one starts from (``second``: its sequence's ``full``), or None."""

    @property
    def key(self) -> tuple[str, str | None]:
        """``(sequence, mode)``."""
        return (self.sequence, self.mode)

    @property
    def label(self) -> str:
        """``sequence/mode`` (or ``sequence``), for messages and the fault hook's file names."""
        return self.sequence if self.mode is None else f"{self.sequence}/{self.mode}"


JobFn = Callable[[BenchJob, "dict[str, Any] | None"], dict[str, Any]]
"""Runs one job: ``(job, the row of job.needs or None) -> row``."""
RowFn = Callable[[BenchJob, dict[str, Any]], None]
"""Called with every finished row, in arrival order."""


class Executor(Protocol):
    """Runs the jobs of a table."""

    name: str
    """``sequential`` or ``ray`` (``results.json`` ``executor``)."""

    def describe(self) -> dict[str, Any]:
        """What ``results.json`` records about the executor besides its name."""
        ...

    def run(self, jobs: list[BenchJob], *, run_job: JobFn, on_row: RowFn) -> None:
        """Run every job (a job after the one it needs) and call ``on_row`` with each row as it arrives. Ctrl-C
        (KeyboardInterrupt) stops the table: the outstanding jobs are dropped and the interrupt is raised again."""
        ...


def failed_row(job: BenchJob, error: str, *, exit_code: int = EXIT_INTERNAL) -> dict[str, Any]:
    """The row of a job that produced none."""
    row: dict[str, Any] = {} if job.mode is None else {"mode": job.mode}
    row.update(sequence=job.sequence, exit_code=exit_code, error=error)
    return row


def _injected_fault(job: BenchJob) -> None:
    """The test-only fault hook (``FAULT_ENV``)."""
    folder = os.environ.get(FAULT_ENV)
    if not folder:
        return
    marker = Path(folder) / (job.sequence if job.mode is None else f"{job.sequence}.{job.mode}")
    if not marker.is_file():
        return
    actions = marker.read_text().split()
    if not actions:
        return
    marker.write_text("\n".join(actions[1:]))
    if actions[0] == "crash":
        os._exit(70)
    raise RuntimeError(f"injected fault ({FAULT_ENV}) in {job.label}")


def attempt_job(run_job: JobFn, job: BenchJob, prior: dict[str, Any] | None, *, attempts: int,
                node: dict[str, Any]) -> dict[str, Any]:
    """Run ``job`` up to ``attempts`` times, until a run ends with exit code 0; the last row, with ``node`` and
    ``attempts``. An exception is a failed row (its traceback printed), not an error of the table; Ctrl-C
    (KeyboardInterrupt) is raised on."""
    row: dict[str, Any] = {}
    for n in range(1, attempts + 1):
        try:
            _injected_fault(job)
            row = run_job(job, prior)
        except Exception as exc:  # one failing run must not lose the other rows of the table
            traceback.print_exc()
            row = failed_row(job, f"{type(exc).__name__}: {exc}")
        row.update(node)
        row["attempts"] = n
        if row.get("exit_code") == 0 or n == attempts:
            return row
        print(f"online3r-bench: {job.label} failed (exit {row.get('exit_code')}: {row.get('error', 'see its run.log')}"
              f"); running it again ({n + 1} of {attempts})", file=sys.stderr, flush=True)
    return row


def this_node() -> dict[str, Any]:
    """``{"node": host name}`` of this machine."""
    return {"node": socket.gethostname()}


class SequentialExecutor:
    """The jobs one after the other in this process, in table order, one attempt each."""

    name = "sequential"

    def describe(self) -> dict[str, Any]:
        """Nothing beyond the name."""
        return {}

    def run(self, jobs: list[BenchJob], *, run_job: JobFn, on_row: RowFn) -> None:
        """See :class:`Executor`."""
        rows: dict[tuple[str, str | None], dict[str, Any]] = {}
        for job in jobs:
            print(f"online3r-bench: {job.label} ...", file=sys.stderr, flush=True)
            row = attempt_job(run_job, job, rows.get(job.needs) if job.needs else None, attempts=1,
                              node=this_node())
            rows[job.key] = row
            on_row(job, row)


def import_ray() -> Any:
    """The ``ray`` module, or :class:`BadInput` saying how to install it."""
    try:
        import ray  # lazy: the optional cluster extra, imported only for --ray
    except ImportError as exc:
        raise BadInput(f"--ray needs Ray, the optional cluster extra: {RAY_INSTALL} (or pip install ray==2.61.0); "
                       f"it is not importable here ({exc})") from None
    return ray


CONNECT_TIMEOUT_S = 10.0
"""How long :func:`check_address` waits for the cluster's port (``ray.init`` itself retries an unreachable address
for minutes)."""


def check_address(address: str) -> None:
    """Raise :class:`BadInput` unless ``address`` is ``local``, ``auto``, or a ``[ray://]HOST:PORT`` whose port
    accepts a connection now."""
    if address in ("local", "auto"):
        return
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise BadInput(f"--ray {address}: expected local, auto, HOST:PORT (a cluster's head, e.g. head:6379) or "
                       "ray://HOST:PORT (the Ray client, e.g. ray://head:10001)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise BadInput(f"--ray {address}: cannot reach a Ray cluster there ({exc.strerror or exc}); start one "
                       "with 'ray start --head' (docs/cluster.md) or use --ray local") from None


def _ray_task(run_job: JobFn, job: BenchJob, prior: dict[str, Any] | None, attempts: int) -> dict[str, Any]:
    """The body of a bench Ray task, on the node that runs it."""
    import ray  # lazy: runs in a Ray worker, where Ray is installed

    node = {**this_node(), "node_id": ray.get_runtime_context().get_node_id()}
    return attempt_job(run_job, job, prior, attempts=attempts, node=node)


def _task_threads(config: dict[str, Any], cpus: float) -> dict[str, Any]:
    """``config`` with the tracker's torch threads fitted to the task's CPUs when it leaves them at 0 ("every
    core": on a shared node that is not the task's)."""
    rt = config.get("runtime", {})
    if rt.get("tracker_threads", 0) != 0:
        return config
    c = max(1, int(cpus))
    if not rt.get("single_process"):
        c = max(1, c - (rt.get("backend_threads", 1) or c) - (rt.get("tuner_threads", 1) or c))
    return {**config, "runtime": {**rt, "tracker_threads": c}}


class RayExecutor:
    """Every job a Ray task (see the module docstring).

    Args:
        address: ``local`` (start a Ray instance on this machine for the table) or the address of a running
            cluster (``ray://HOST:10001``, ``HOST:6379``, ``auto``).
        cpus_per_task: CPUs a task reserves; None: 1 for a single-process run, 4 for a multiprocess one (tracker,
            backend, tuner, ingestion), at most the CPUs of the largest node.
        gpus_per_task: GPUs a task reserves; None: 1 when the run's device is ``cuda`` (or ``auto`` and the cluster
            has GPUs), else 0.
        device: the run config's ``model.device``.
        single_process: the run config's ``runtime.single_process``.
    """

    name = "ray"

    def __init__(self, address: str, *, cpus_per_task: float | None = None, gpus_per_task: float | None = None,
                 device: str = "auto", single_process: bool = False) -> None:
        for flag, v in (("--ray-cpus-per-task", cpus_per_task), ("--ray-gpus-per-task", gpus_per_task)):
            if v is not None and v < 0:
                raise BadInput(f"{flag} must be >= 0, got {v}")
        self.ray = import_ray()
        self.address = address
        self._owned = False
        self._restore: tuple[Any, dict[str, str]] = (signal.SIG_DFL, {})
        self._connect()
        try:
            self.cpus, self.gpus = self._resources(cpus_per_task, gpus_per_task, device=device,
                                                   single_process=single_process)
        except BaseException:
            self.close()
            raise

    def _connect(self) -> None:
        ray = self.ray
        check_address(self.address)
        if ray.is_initialized():  # a Ray this process started already (tests share one): use it, leave it running
            return
        # ray.init installs a SIGTERM handler and sets a few variables in this process: put them back in close()
        self._restore = (signal.getsignal(signal.SIGTERM), dict(os.environ))
        try:
            if self.address == "local":
                os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # a local table reports nothing anywhere
                loopback_only(ray)
                ray.init(address="local", num_cpus=os.cpu_count() or 1, include_dashboard=False,
                         object_store_memory=LOCAL_OBJECT_STORE_BYTES)
            else:
                ray.init(address=self.address)
        except (ConnectionError, ValueError, RuntimeError, TimeoutError) as exc:
            raise BadInput(f"--ray {self.address}: cannot start or join Ray: {type(exc).__name__}: {exc} "
                           "(see docs/cluster.md: 'ray start --head' on the head node, then --ray HEAD:6379)") from None
        self._owned = True

    def _resources(self, cpus: float | None, gpus: float | None, *, device: str,
                   single_process: bool) -> tuple[float, float]:
        nodes = [n.get("Resources", {}) for n in self.ray.nodes() if n.get("Alive")]
        max_cpu = max((r.get("CPU", 0.0) for r in nodes), default=0.0)
        max_gpu = max((r.get("GPU", 0.0) for r in nodes), default=0.0)
        if gpus is None:
            gpus = 1.0 if device.startswith("cuda") or (device == "auto" and max_gpu > 0) else 0.0
        if cpus is None:
            cpus = min(1.0 if single_process else 4.0, max(1.0, max_cpu))
        if cpus > max_cpu:
            raise BadInput(f"--ray-cpus-per-task {cpus}: no node of the cluster has that many CPUs (largest: "
                           f"{max_cpu:g})")
        if gpus > max_gpu:
            raise BadInput(f"--ray-gpus-per-task {gpus}: no node of the cluster has that many GPUs (largest: "
                           f"{max_gpu:g}); --device cpu runs without one")
        return float(cpus), float(gpus)

    def describe(self) -> dict[str, Any]:
        """The address, the resources per task and the cluster's nodes."""
        return {"ray": {"address": self.address, "cpus_per_task": self.cpus, "gpus_per_task": self.gpus,
                        "attempts": RAY_ATTEMPTS, "max_retries": 1,
                        "nodes": sorted(n.get("NodeManagerHostname", "?") for n in self.ray.nodes()
                                        if n.get("Alive"))}}

    def run(self, jobs: list[BenchJob], *, run_job: JobFn, on_row: RowFn) -> None:
        """See :class:`Executor`."""
        ray = self.ray
        task = ray.remote(_ray_task).options(num_cpus=self.cpus, num_gpus=self.gpus, max_retries=1,
                                             retry_exceptions=False)
        jobs_of: dict[Any, BenchJob] = {}
        ref_of: dict[tuple[str, str | None], Any] = {}
        for job in jobs:
            job = replace(job, config=_task_threads(job.config, self.cpus))
            # a job that needs another one's row gets that task's result as its argument: Ray starts it after
            prior = ref_of.get(job.needs) if job.needs else None
            ref = task.remote(run_job, job, prior, RAY_ATTEMPTS)
            jobs_of[ref], ref_of[job.key] = job, ref
        print(f"online3r-bench: {len(jobs)} Ray tasks submitted ({self.cpus:g} CPU, {self.gpus:g} GPU each)",
              file=sys.stderr, flush=True)
        pending = list(jobs_of)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1, timeout=1.0)  # short waits: Ctrl-C is seen
                for ref in done:
                    job = jobs_of[ref]
                    try:
                        row = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # its worker or node died twice, or what it needs failed
                        row = failed_row(job, f"{type(exc).__name__}: {_last_line(exc)}")
                    print(f"online3r-bench: {job.label} done on {row.get('node', '?')} (exit {row.get('exit_code')}"
                          f", attempt {row.get('attempts', '-')})", file=sys.stderr, flush=True)
                    on_row(job, row)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref)
            print(f"online3r-bench: cancelled {len(pending)} outstanding Ray tasks", file=sys.stderr, flush=True)
            raise

    def close(self) -> None:
        """Stop the Ray instance this executor started (``local``); a joined cluster or a Ray this process had
        started before is left running."""
        if self._owned:
            self._owned = False
            t0 = time.monotonic()
            self.ray.shutdown()
            handler, env = self._restore
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, handler)
            for k in set(os.environ) - set(env):
                del os.environ[k]
            if self.address == "local":
                loopback_only(self.ray, on=False)
            print(f"online3r-bench: local Ray stopped ({time.monotonic() - t0:.1f} s)", file=sys.stderr, flush=True)


SINGLE_NODE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch between cluster mode and single-node mode (despite its name, on every platform): ``0`` makes the
node's address 127.0.0.1, and Ray's servers (GCS, raylet, workers) then listen on the loopback interface only."""


def loopback_only(ray: Any, *, on: bool = True) -> None:
    """Make a Ray instance this process starts listen on 127.0.0.1 only (``--ray local``; Ray's default is every
    interface), or undo it. Sets :data:`SINGLE_NODE_ENV` for the processes Ray starts and the constant Ray read from
    it at import (``ray._private.ray_constants.ENABLE_RAY_CLUSTER``) for this one."""
    if on:
        os.environ[SINGLE_NODE_ENV] = "0"
    else:
        os.environ.pop(SINGLE_NODE_ENV, None)
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    if constants is not None and hasattr(constants, "ENABLE_RAY_CLUSTER"):
        # Ray's own default: cluster mode except on macOS and Windows
        constants.ENABLE_RAY_CLUSTER = False if on else sys.platform not in ("darwin", "win32")


def _last_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[-1] if text else type(exc).__name__
