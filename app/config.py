"""The typed run configuration of ``online3r-app``: dataclasses, YAML loading and validation.

A YAML file given with ``--config`` mirrors the nesting below (``source:``, ``model:``, ``tuning:``, ``viewer:``,
``runtime:``, ``output:``); command-line flags override it. Unknown keys are errors (a typo must not be ignored).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

TUNING_MODES = ("off", "local", "global", "full")
PREDICTORS = ("network", "oracle")


class ConfigError(ValueError):
    """The run configuration is invalid; the message says which setting and what to do."""


THREAD_ROLES = ("tracker", "backend", "tuner", "viewer", "ingest")
"""Processes that get an explicit torch thread count (``runtime.<role>_threads``)."""


def resolve_threads(runtime: dict[str, Any], role: str) -> int:
    """Torch CPU threads for ``role`` from a run config's ``runtime`` section (plain dict): its
    ``<role>_threads`` value, 0 meaning every core (``os.cpu_count()``); roles without a field get 1."""
    import os

    n = int(runtime.get(f"{role}_threads", 1) if role in THREAD_ROLES else 1)
    return max(1, os.cpu_count() or 1) if n == 0 else max(1, n)


def asdict_runtime(r: Any) -> dict[str, Any]:
    """The thread fields of a ``RuntimeConfig`` as a plain dict."""
    return {f"{role}_threads": getattr(r, f"{role}_threads") for role in THREAD_ROLES}


@dataclass
class SourceConfig:
    """Where frames come from (exactly one of video, dataset, camera, demo)."""

    video: str | None = None
    """Video file to run on (replay mode)."""
    dataset: str | None = None
    """Dataset sequence folder (TUM RGB-D, 7-Scenes, NRGBD, EuRoC, or a folder of images)."""
    dataset_format: str = "auto"
    """Format of ``dataset``: auto, tum, 7scenes, nrgbd, euroc, folder."""
    camera: int | None = None
    """Live camera device index (live mode: frames are dropped when the tracker lags)."""
    demo: bool = False
    """Run on the bundled demo sequence (``app.demo``)."""
    calib: str | None = None
    """Calibration YAML (fx, fy, cx, cy[, distortion]) overriding the source's intrinsics."""
    max_frames: int | None = None
    """Stop after this many frames (after striding)."""
    stride: int = 1
    """Use every N-th frame of the source."""
    realtime: bool = False
    """Pace a video or dataset at its frame rate and drop frames when the tracker lags (live mode without a camera)."""
    fps: float = 30.0
    """Frame rate for ``realtime`` pacing when the source does not state one."""

    def kind(self) -> str:
        """Which input is selected: ``video``, ``dataset``, ``camera`` or ``demo``."""
        chosen = [k for k, v in (("video", self.video), ("dataset", self.dataset), ("camera", self.camera),
                                 ("demo", self.demo or None)) if v is not None]
        if len(chosen) != 1:
            got = ", ".join(chosen) if chosen else "none"
            raise ConfigError(f"give exactly one input: --video FILE, --dataset DIR, --camera INDEX or --demo "
                              f"(got {got})")
        return chosen[0]

    @property
    def live(self) -> bool:
        """True for a camera or ``realtime`` pacing (frames may be dropped)."""
        return self.camera is not None or self.realtime


@dataclass
class ModelConfig:
    """The network and the predictor."""

    checkpoint: str | None = None
    """MASt3R checkpoint (``.pth`` / ``.safetensors``); None = the bundled demo network."""
    predictor: str = "network"
    """``network`` (MASt3R) or ``oracle`` (ground-truth depth and poses of the source; for testing)."""
    device: str = "auto"
    """Torch device: ``auto`` (cuda if available, else cpu), ``cpu``, ``cuda``, ``cuda:1``, ..."""
    prompt: str | None = None
    """Initial visual prompt (``.safetensors`` written by a previous run)."""
    image_size: int | None = None
    """Network input size: 512 (long side), 224 (square crop), 0 (the source's own size cropped to multiples of 16;
    for small inputs) or None = automatic (0 for ``--demo``, whose network was trained at the demo's size, else
    512)."""


@dataclass
class TuningConfig:
    """Online prompt tuning."""

    mode: str | None = None
    """``off``, ``local`` (local loss only), ``global`` (global loss only) or ``full`` (both); None = automatic:
    ``full``, but ``off`` with the oracle predictor (its tracker does not use the prompt). A value given wins."""
    lam: float = 0.5
    """λ in L_total = λ·L_local + (1-λ)·L_global (paper Eq. 6); used in mode ``full``; in [0, 1]."""
    lr: float = 1e-4
    """AdamW learning rate of the prompt tokens."""
    iters_per_keyframe: int = 32
    """Optimizer iterations run for each new keyframe (paper Table 4: 32)."""
    backlog: str = "newest"
    """When keyframes arrive faster than tuning: ``newest`` (train on the newest pending keyframe, drop the others)
    or ``fifo`` (every pending keyframe in order, the oldest dropped beyond ``max_backlog``)."""
    max_backlog: int = 4
    """Bound on the queue of keyframes waiting to be tuned on; older ones beyond it are dropped (and counted)."""


@dataclass
class ViewerConfig:
    """The browser viewer."""

    enabled: bool = True
    """Start the viewer (``--no-viewer`` to run headless)."""
    host: str = "127.0.0.1"
    """Interface the viewer binds to (0.0.0.0 exposes it to the network)."""
    port: int = 8080
    """Viewer port (the next free one is used when busy)."""
    wait_for_browser_s: float = 0.0
    """Hold the start of the run until a browser has the viewer page open, at most this many seconds (0 = start
    at once). Open the printed URL while it waits to watch a run from its first frame (``--viewer-wait``)."""
    max_update_hz: float = 10.0
    """At most this many viewer refreshes per second (newer state replaces older state not drawn yet)."""


@dataclass
class RuntimeConfig:
    """Processes and transport."""

    single_process: bool = False
    """Run every component in this process, deterministically (tests, benchmarks)."""
    bus: str = "ipc"
    """``ipc`` (private runtime directory) or ``tcp`` (so that a tuner or viewer can run on another machine)."""
    bus_host: str = "127.0.0.1"
    """Interface the tcp bus binds to."""
    bus_port: int = 5750
    """First tcp port of the bus (the second is ``bus_port + 1``)."""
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
    remote_roles: list = field(default_factory=list)
    """Roles (``tuner``, ``viewer``) not started here but joined from another machine with ``python -m app.remote``
    (needs ``bus: tcp``); the app waits for them in the handshake."""
    worker_modules: dict = field(default_factory=dict)
    """Advanced: replace a role's module (``{"tuner": "my.module"}``; it must define ``run_worker`` / ``make_node``)."""
    tracker_threads: int = 0
    """Torch CPU threads of the tracker process (0 = every core of the machine); also used by ``--single-process``,
    where all components share one process."""
    backend_threads: int = 1
    """Torch CPU threads of the backend process (0 = every core)."""
    tuner_threads: int = 1
    """Torch CPU threads of the tuner process (0 = every core)."""
    viewer_threads: int = 1
    """Torch CPU threads of the viewer process (0 = every core)."""
    ingest_threads: int = 1
    """Torch CPU threads of the ingestion process (0 = every core)."""

    def threads_for(self, role: str) -> int:
        """Torch CPU threads for ``role`` (``tracker``, ``backend``, ``tuner``, ``viewer``, ``ingest``), >= 1."""
        return resolve_threads(asdict_runtime(self), role)


@dataclass
class OutputConfig:
    """What is written where."""

    out: str | None = None
    """Output folder; None = a fresh timestamped folder under ``./online3r-runs/``."""
    conf_threshold: float = 1.5
    """Average confidence a map point needs to be written to ``map.ply``."""
    keyframe_files: bool = True
    """Write ``keyframes/`` (image, pointmap, confidence per keyframe)."""


@dataclass
class FrontendOptions:
    """Overrides of the tracker's frontend settings; empty = MASt3R-SLAM's defaults (``frontend/config.py``).

    Keys are field names of ``frontend.config.MatchingConfig`` and ``TrackingConfig``. The CPU speed options
    (README "Speed") are set here, e.g. in a ``--config`` YAML file::

        frontend:
          matching: {refine_compile: inductor, match_compile: inductor, radius: 1}
          tracking: {subsample: 2}
    """

    matching: dict[str, Any] = field(default_factory=dict)
    """``MatchingConfig`` fields (matching and descriptor refinement), e.g. ``radius``, ``refine_compile``."""
    tracking: dict[str, Any] = field(default_factory=dict)
    """``TrackingConfig`` fields (Gauss-Newton tracking), e.g. ``subsample``."""

    def validate(self) -> None:
        """Build both frontend configs once; an unknown field or a bad value raises :class:`ConfigError`."""
        from frontend.config import MatchingConfig, TrackingConfig
        from frontend.errors import FrontendConfigError

        for name, cls, values in (("matching", MatchingConfig, self.matching),
                                  ("tracking", TrackingConfig, self.tracking)):
            try:
                cls(**values)
            except (TypeError, ValueError, FrontendConfigError) as exc:
                raise ConfigError(f"frontend.{name}: {exc}") from None


@dataclass
class RunConfig:
    """Everything one ``online3r-app`` run needs."""

    source: SourceConfig = field(default_factory=SourceConfig)
    """Input."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Network / predictor."""
    tuning: TuningConfig = field(default_factory=TuningConfig)
    """Prompt tuning."""
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
    """Viewer."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Processes and transport."""
    output: OutputConfig = field(default_factory=OutputConfig)
    """Outputs."""
    frontend: FrontendOptions = field(default_factory=FrontendOptions)
    """Frontend overrides (matching, tracking); empty = MASt3R-SLAM's defaults."""
    calibrated: bool = False
    """Calibrated mode: use the source's (or ``--calib``) intrinsics in tracking and the backend."""
    log_level: str = "INFO"
    """Logging level: DEBUG, INFO, WARNING, ERROR."""

    def validate(self) -> RunConfig:
        """Check every setting; raises :class:`ConfigError`. Returns self."""
        self.source.kind()
        s, m, r = self.source, self.model, self.runtime
        if s.stride < 1:
            raise ConfigError(f"--stride must be >= 1, got {s.stride}")
        if s.max_frames is not None and s.max_frames < 1:
            raise ConfigError(f"--max-frames must be >= 1, got {s.max_frames}")
        if s.fps <= 0:
            raise ConfigError(f"fps must be > 0, got {s.fps}")
        if m.predictor not in PREDICTORS:
            raise ConfigError(f"--predictor must be one of {', '.join(PREDICTORS)}, got {m.predictor!r}")
        if m.image_size not in (None, 0, 224, 512):
            raise ConfigError(f"image_size must be 224 or 512 (or 0 = native size), got {m.image_size}")
        if self.tuning.mode is not None and self.tuning.mode not in TUNING_MODES:
            raise ConfigError(f"--tuning must be one of {', '.join(TUNING_MODES)}, got {self.tuning.mode!r}")
        if r.bus not in ("ipc", "tcp"):
            raise ConfigError(f"--bus must be ipc or tcp, got {r.bus!r}")
        if not 0 < r.bus_port < 65535:
            raise ConfigError(f"--bus-port must be in 1..65534, got {r.bus_port}")
        if not 0 <= self.viewer.port < 65536:
            raise ConfigError(f"--viewer-port must be in 0..65535, got {self.viewer.port}")
        if not self.viewer.wait_for_browser_s >= 0:
            raise ConfigError(f"--viewer-wait must be >= 0 seconds, got {self.viewer.wait_for_browser_s}")
        if not self.viewer.max_update_hz > 0:
            raise ConfigError(f"viewer.max_update_hz must be > 0, got {self.viewer.max_update_hz}")
        bad = [x for x in r.remote_roles if x not in ("tuner", "viewer")]
        if bad:
            raise ConfigError(f"--remote accepts tuner and viewer only, got {bad}")
        if r.remote_roles and r.single_process:
            raise ConfigError("--remote workers cannot join a --single-process run")
        if r.remote_roles and r.bus != "tcp":
            raise ConfigError("remote workers need the tcp bus: add --bus tcp (and --bus-host 0.0.0.0 to accept "
                              "other machines)")
        if r.queue_size < 1:
            raise ConfigError(f"queue_size must be >= 1, got {r.queue_size}")
        for name in ("heartbeat_s", "worker_timeout_s", "startup_timeout_s", "stop_timeout_s", "stall_timeout_s"):
            if getattr(r, name) <= 0:
                raise ConfigError(f"runtime.{name} must be > 0, got {getattr(r, name)}")
        for role in THREAD_ROLES:
            if getattr(r, f"{role}_threads") < 0:
                raise ConfigError(f"runtime.{role}_threads must be >= 0 (0 = every core), got "
                                  f"{getattr(r, f'{role}_threads')}")
        t = self.tuning
        if not 0.0 <= t.lam <= 1.0:
            raise ConfigError(f"tuning.lam must be in [0, 1], got {t.lam}")
        if not t.lr > 0:
            raise ConfigError(f"tuning.lr must be > 0, got {t.lr}")
        if t.iters_per_keyframe < 1:
            raise ConfigError(f"tuning.iters_per_keyframe must be >= 1, got {t.iters_per_keyframe}")
        if t.backlog not in ("newest", "fifo"):
            raise ConfigError(f"tuning.backlog must be newest or fifo, got {t.backlog!r}")
        if t.max_backlog < 1:
            raise ConfigError(f"tuning.max_backlog must be >= 1, got {t.max_backlog}")
        if self.output.conf_threshold < 0:
            raise ConfigError(f"conf_threshold must be >= 0, got {self.output.conf_threshold}")
        self.frontend.validate()
        if self.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise ConfigError(f"log_level must be DEBUG, INFO, WARNING or ERROR, got {self.log_level!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (for YAML, ``summary.json`` and the worker specs)."""
        return dataclasses.asdict(self)


def _merge(obj: Any, data: dict[str, Any], where: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"unknown config key {where + key!r}; known keys: {', '.join(known)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            _merge(current, value, f"{where}{key}.")
            continue
        if value is not None and current is not None and not isinstance(value, type(current)):
            if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            else:
                raise ConfigError(f"config key {where + key!r} must be {type(current).__name__}, got {value!r}")
        setattr(obj, key, value)


def config_from_dict(data: dict[str, Any], *, base: RunConfig | None = None) -> RunConfig:
    """A RunConfig from nested plain data (unknown keys and wrong types raise :class:`ConfigError`)."""
    cfg = base or RunConfig()
    _merge(cfg, data or {}, "")
    return cfg


def load_config(path: str | Path) -> RunConfig:
    """Read a YAML run config (safe loader; nothing is evaluated)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {p} is not valid YAML: {exc}") from exc
    return config_from_dict(data or {})


def save_config(cfg: RunConfig, path: str | Path) -> None:
    """Write ``cfg`` as YAML (loadable with :func:`load_config`)."""
    Path(path).write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
