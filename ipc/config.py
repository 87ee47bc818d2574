"""The one policy for configuration trees, and the runtime section every process reads.

Every component owns its ``@dataclass`` config (a docstring under every field) in its own package; ``app.config``
composes them into the run's tree (``RunConfig``). This module, below every component, holds what they share:

* :func:`from_plain` builds (or updates) a config dataclass from nested plain data (a YAML mapping, command-line
  flags): unknown keys, values of the wrong type and values a component's own validation refuses all raise
  :class:`ConfigError` naming the key's full dotted path (``tuning.lam: ...``);
* :func:`to_plain` is the inverse (plain data that ``yaml.safe_dump`` writes and :func:`from_plain` reads back);
* :class:`RuntimeConfig`, the processes and transport section (bus, queue, heartbeats, timeouts, torch threads).

Values are checked against the fields' annotations (``int``, ``float`` (ints accepted, and numbers YAML reads as
strings: ``1e-5``, ``inf``), ``bool``, ``str``,
``X | None``, ``Literal[...]``, ``tuple[...]``, ``list[X]``, ``dict[K, V]``, nested dataclasses); a component's
``__post_init__`` checks the rest and raises a ``ValueError`` whose message becomes the ConfigError's.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import os
import textwrap
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal


class ConfigError(ValueError):
    """The run configuration is invalid; the message names the setting (dotted path) and what to do."""


# ------------------------------------------------------------------------------------------------- the policy

def from_plain(base: Any, data: Any, *, path: str = "", derived: dict[str, str] | None = None) -> Any:
    """``base`` (a config dataclass instance, or a dataclass type for its defaults) with ``data`` applied.

    ``data`` is a mapping of field names to values (nested mappings for nested dataclasses). Returns a new instance
    (``base`` is not changed). ``derived`` maps dotted paths that may not be set (they follow another setting) to
    the setting they follow. Raises :class:`ConfigError` naming the dotted path of the first bad key.
    """
    obj = base() if isinstance(base, type) else base
    if data is None:
        return obj
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: expected a mapping of settings, got {type(data).__name__} {data!r}")
    hints = typing.get_type_hints(type(obj))
    known = [f.name for f in dataclasses.fields(obj) if f.init]
    for key, value in data.items():
        where = f"{path}.{key}" if path else str(key)
        if key not in known:
            raise ConfigError(f"unknown config key {where!r}; known keys{' of ' + path if path else ''}: "
                              f"{', '.join(known)}")
        if derived and where in derived:
            raise ConfigError(f"config key {where!r} cannot be set: it follows {derived[where]!r}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            new = from_plain(current, value, path=where, derived=derived)
        else:
            new = _coerce(value, hints[key], where)
        try:
            obj = dataclasses.replace(obj, **{key: new})
        except ConfigError:
            raise
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return obj


def to_plain(obj: Any) -> Any:
    """Nested plain data (dicts, lists, scalars) of a config dataclass; tuples become lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    return obj


def leaves(obj: Any, *, path: str = "") -> dict[str, Any]:
    """Every leaf of a config tree by dotted path (``{"tuning.lam": 0.5, ...}``)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        where = f"{path}.{f.name}" if path else f.name
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out.update(leaves(v, path=where))
        else:
            out[where] = to_plain(v)
    return out


def report(tree: Any, *sections: str, **effective: Any) -> dict[str, Any]:
    """What a worker tells the app it runs with (the ``config`` of its Ready info, in ``summary.json``
    ``worker_info``): the plain data of the run's ``sections`` it reads from ``tree``, and of the ``effective``
    sections as it derived them (e.g. ``backend=`` the backend config with the CPU cap applied)."""
    out = {name: to_plain(getattr(tree, name)) for name in sections if hasattr(tree, name)}
    out.update({name: to_plain(value) for name, value in effective.items()})
    return out


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass ``cls`` (the project's convention), by field name (cached: do not
    modify the result)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for a, b in zip(body, body[1:], strict=False):
            if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
                    and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)):
                docs[a.target.id] = " ".join(b.value.value.split())
    return docs


@functools.cache
def leaf_specs(cls: type, *, path: str = "") -> dict[str, tuple[Any, str]]:
    """Every leaf of the config dataclass ``cls`` by dotted path: ``(annotation, docstring)`` (cached: do not modify
    the result)."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    out: dict[str, tuple[Any, str]] = {}
    for f in dataclasses.fields(cls):
        where = f"{path}.{f.name}" if path else f.name
        tp = hints[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            out.update(leaf_specs(tp, path=where))
        else:
            out[where] = (tp, docs.get(f.name, ""))
    return out


_YAML_BOOL_WORDS = {True: ("yes", "on", "true", "y"), False: ("no", "off", "false", "n")}
"""Words YAML 1.1 (PyYAML) reads as ``True`` / ``False``; a ``Literal`` leaf that has one of them takes it back."""


def accepts_str(tp: Any) -> bool:
    """True when a leaf of annotation ``tp`` takes free text (``str``, ``str | None``)."""
    return tp is str or (typing.get_origin(tp) in (typing.Union, types.UnionType) and str in typing.get_args(tp))


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """``value`` checked (and converted: int -> float, list -> tuple) against the annotation ``tp``."""
    bad = ConfigError(f"config key {where!r} must be {_type_name(tp)}, got {value!r}")
    if tp is Any:
        return value
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            if type(None) in args:
                return None
            raise bad
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError:
                continue
        raise bad
    if origin is Literal:
        if value in args and not isinstance(value, bool):
            return value
        if isinstance(value, bool):  # YAML 1.1 reads off/on/no/yes as booleans: take the literal spelled so
            words = [a for a in args if isinstance(a, str) and a.lower() in _YAML_BOOL_WORDS[value]]
            if len(words) == 1:
                return words[0]
        raise bad
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads 1e-5 (no dot) and inf as strings: take them as the number
            try:
                return float(value.strip())
            except ValueError:
                raise bad from None
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad
    if origin is tuple or tp is tuple:
        if not isinstance(value, (list, tuple)):
            raise bad
        if args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise bad
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
        return tuple(_coerce(v, args[0], f"{where}[{i}]") if args else v for i, v in enumerate(value))
    if origin is list or tp is list:
        if not isinstance(value, (list, tuple)):
            raise bad
        return [_coerce(v, args[0], f"{where}[{i}]") if args else v for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise bad
        if args:
            return {_coerce(k, args[0], where): _coerce(v, args[1], f"{where}.{k}") for k, v in value.items()}
        return dict(value)
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise bad


# ------------------------------------------------------------------------------------------------- runtime

THREAD_ROLES = ("tracker", "backend", "tuner", "viewer", "ingest")
"""Processes that get an explicit torch thread count (``runtime.<role>_threads``)."""

ROLES = ("ingest", "tracker", "backend", "tuner", "viewer")
"""Worker roles of a run."""

NICE_ROLES = ("tuner", "backend")
"""Processes with a configurable niceness (``runtime.<role>_nice``; the viewer has its own, ``viewer.nice``)."""


SchedClass = Literal["normal", "idle"]
"""Scheduling class of a worker process (``runtime.tuner_sched``)."""


@dataclass
class RuntimeConfig:
    """Processes and transport (read by the app and by every worker process)."""

    single_process: bool = False
    """Run every component in this process, deterministically (tests, benchmarks)."""
    bus: Literal["ipc", "tcp"] = "ipc"
    """``ipc`` (private runtime directory) or ``tcp`` (so that a tuner or viewer can run on another machine)."""
    bus_host: str = "127.0.0.1"
    """Interface the tcp bus binds to."""
    bus_port: int = 5750
    """First tcp port of the bus (the second is ``bus_port + 1``)."""
    bus_keys: str | None = None
    """CURVE keys of the tcp bus (every tcp bus is encrypted and admits only clients with the run's keys).
    ``null``: fresh keys made per run, the remote workers' copy in the run's private runtime folder (the app prints
    the command that copies it); a tcp bus bound beyond loopback refuses to start without an explicit choice:
    ``run`` (those per-run keys) or a directory DIR (keys kept across runs; made there when DIR does not exist,
    the remote workers copy ``DIR/remote``). Ignored by the ``ipc`` bus."""
    bus_insecure: bool = False
    """Run the tcp bus in plaintext without authentication (anyone who reaches its ports can read the run and send
    it messages): only on a trusted network. The app says so at start. Ignored by the ``ipc`` bus."""
    keyframe_buffer: Literal["shm", "run-folder"] = "shm"
    """Where the shared keyframe buffer's files live (``ipc/keyframe_buffer.py``): ``shm`` on the RAM file system
    ``/dev/shm`` (RAM for the whole run: at 128x96 about 276 KiB per keyframe, 4.4 MiB at 512x384), or
    ``run-folder``: memory-mapped files in a private folder inside the run's output folder, on disk, whose pages the
    kernel's page cache keeps while they are used and may drop (old keyframes) and read back when a loop closure or
    the tuner needs them; removed at the end of the run like the ``shm`` one."""
    queue_size: int = 8
    """Frames queued between ingestion and the tracker."""
    heartbeat_s: float = 0.5
    """Seconds between worker heartbeats."""
    worker_timeout_s: float = 300.0
    """A live worker process silent for this long is considered hung and killed (a dead process is noticed at once
    through its sentinel; workers beat between steps, and one network step on a CPU can take a minute)."""
    startup_timeout_s: float = 180.0
    """How long the workers may take to become ready (loading the network included)."""
    stop_timeout_s: float = 60.0
    """How long the workers may take to finish after the end of the stream (or an interrupt)."""
    stall_timeout_s: float = 10.0
    """A pipeline that makes no progress for this long is stuck and the run stops with exit code 1 (outputs
    written): the tracker alive and waiting for frames while ingestion has exited, is blocked on a full queue or
    waits for the end acknowledgement. The log names which process waits for what."""
    remote_roles: list[str] = field(default_factory=list)
    """Roles (``tuner``, ``viewer``) not started here but joined from another machine with ``python -m app.remote``
    (needs ``bus: tcp``); the app waits for them in the handshake."""
    worker_modules: dict[str, str] = field(default_factory=dict)
    """Advanced: replace a role's module (``{"tuner": "my.module"}``; it must define ``run_worker`` / ``make_node``)."""
    tracker_threads: int = 0
    """Torch CPU threads of the tracker process. 0 = the cores the backend and the tuner leave free (every core
    less ``backend_threads`` and ``tuner_threads``, at least 1: one thread on a 2-core machine, where two threads
    fighting the tuner and the backend were measured 3-16x slower than one); with ``--single-process``, where all
    components share one process and run in turn, 0 = every core."""
    backend_threads: int = 1
    """Torch CPU threads of the backend process (0 = every core)."""
    tuner_threads: int = 1
    """Torch CPU threads of the tuner process (0 = every core)."""
    viewer_threads: int = 1
    """Torch CPU threads of the viewer process (0 = every core)."""
    ingest_threads: int = 1
    """Torch CPU threads of the ingestion process (0 = every core)."""
    tuner_nice: int = 10
    """Niceness the tuner process adds to itself at start (``os.nice``; 0 = unchanged, at most 19): the tracker
    comes first, the tuner takes the CPU time the tracker leaves. Multiprocess runs only (``--single-process``
    runs the components in turn in one process)."""
    backend_nice: int = 0
    """Niceness the backend process adds to itself at start (as ``tuner_nice``; 0 = unchanged)."""
    tuner_sched: SchedClass = "normal"
    """Scheduling class of the tuner process: ``normal`` = the ordinary time-sharing class at ``tuner_nice``;
    ``idle`` = Linux ``SCHED_IDLE`` (the tuner runs only on CPU time the other processes leave; where the system
    lacks it, niceness 19 and a one-line warning). Multiprocess runs only. ``summary.json``
    ``workers.tuner.sched_policy`` reports the class the tuner ran in."""

    def __post_init__(self) -> None:
        if self.bus not in ("ipc", "tcp"):
            raise ConfigError(f"runtime.bus must be ipc or tcp (--bus), got {self.bus!r}")
        if not 0 < self.bus_port < 65535:
            raise ConfigError(f"runtime.bus_port must be in 1..65534 (--bus-port), got {self.bus_port}")
        if self.bus_insecure and self.bus_keys:
            raise ConfigError("runtime.bus_insecure (--bus-insecure) and runtime.bus_keys (--bus-keys) contradict "
                              "each other: keep one")
        if self.queue_size < 1:
            raise ConfigError(f"runtime.queue_size must be >= 1, got {self.queue_size}")
        for name in ("heartbeat_s", "worker_timeout_s", "startup_timeout_s", "stop_timeout_s", "stall_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"runtime.{name} must be > 0, got {getattr(self, name)}")
        for role in THREAD_ROLES:
            if getattr(self, f"{role}_threads") < 0:
                raise ConfigError(f"runtime.{role}_threads must be >= 0 (0 = every core), got "
                                  f"{getattr(self, f'{role}_threads')}")
        for role in NICE_ROLES:
            if not 0 <= getattr(self, f"{role}_nice") <= 19:
                raise ConfigError(f"runtime.{role}_nice must be in 0..19 (0 = unchanged), got "
                                  f"{getattr(self, f'{role}_nice')}")
        if self.tuner_sched not in ("normal", "idle"):
            raise ConfigError(f"runtime.tuner_sched must be normal or idle, got {self.tuner_sched!r}")
        bad = [x for x in self.remote_roles if x not in ("tuner", "viewer")]
        if bad:
            raise ConfigError(f"runtime.remote_roles (--remote) accepts tuner and viewer only, got {bad}")
        unknown = [r for r in self.worker_modules if r not in ROLES]
        if unknown:
            raise ConfigError(f"runtime.worker_modules: unknown role(s) {unknown}; roles: {', '.join(ROLES)}")

    def threads_for(self, role: str, *, single_process: bool = False) -> int:
        """Torch CPU threads for ``role`` (``tracker``, ``backend``, ``tuner``, ``viewer``, ``ingest``), >= 1; roles
        without a field get 1. 0 in the config means every core (``os.cpu_count()``), except for the tracker of a
        multiprocess run: every core less the backend's and the tuner's threads (see ``tracker_threads``)."""
        cores = max(1, os.cpu_count() or 1)
        n = int(getattr(self, f"{role}_threads")) if role in THREAD_ROLES else 1
        if n > 0:
            return n
        if role == "tracker" and not single_process:
            return max(1, cores - self.threads_for("backend") - self.threads_for("tuner"))
        return cores

    def nice_for(self, role: str) -> int:
        """Niceness increment for ``role`` (``runtime.<role>_nice``; 0 for roles without a field)."""
        return int(getattr(self, f"{role}_nice")) if role in NICE_ROLES else 0


__all__ = ["NICE_ROLES", "ROLES", "THREAD_ROLES", "ConfigError", "RuntimeConfig", "SchedClass", "accepts_str",
           "field_docs", "from_plain", "leaf_specs", "leaves", "report", "to_plain"]
