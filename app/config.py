"""The typed run configuration of ``online3r-app``: the components' configs composed into one tree.

Each section is owned by the component that reads it (a docstring under every field there):

========== ======================================= ==========================================
section    class                                   read by
========== ======================================= ==========================================
source     ``frontend.config.SourceConfig``        ingestion (and the app, for the ground truth)
model      ``model.run_config.ModelConfig``        tracker, backend, tuner
frontend   ``frontend.config.FrontendConfig``      tracker (``use_calib`` follows ``calibrated``)
backend    ``backend.config.BackendConfig``        backend (``solver.use_calib`` follows ``calibrated``)
tuning     ``tuner.config.TuningConfig``           tuner
viewer     ``viewer.config.ViewerConfig``          viewer
runtime    ``ipc.config.RuntimeConfig``            the app and every worker (bus, queue, threads)
output     :class:`OutputConfig`                   the app (outputs)
========== ======================================= ==========================================

A YAML file given with ``--config`` mirrors this nesting; command-line flags override it. One validation policy
(``ipc.config.from_plain``): unknown keys, wrongly typed values and values a component refuses raise
:class:`ConfigError` naming the key's full dotted path. ``online3r-app --print-config`` writes the effective tree
in the form ``--config`` reads back. Worker processes get the tree itself (``ipc.worker_link.WorkerSpec.config``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import yaml

from backend.config import BackendConfig
from frontend.config import FrontendConfig, SourceConfig
from ipc.config import THREAD_ROLES, ConfigError, RuntimeConfig, from_plain, leaves, to_plain
from model.run_config import PREDICTORS, ModelConfig
from tuner.config import TuningConfig
from viewer.config import ViewerConfig

TUNING_MODES = ("auto", "off", "local", "global", "full")

DERIVED = {"frontend.use_calib": "calibrated", "backend.solver.use_calib": "calibrated"}
"""Leaves that follow another setting (``RunConfig.validate`` sets them) and cannot be set themselves."""


@dataclass
class OutputConfig:
    """What is written where."""

    out: str | None = None
    """Output folder; None = a fresh timestamped folder under ``./online3r-runs/``."""
    conf_threshold: float = 1.5
    """Average confidence a map point needs to be written to ``map.ply``."""
    keyframe_files: bool = True
    """Write ``keyframes/`` (image, pointmap, confidence per keyframe)."""
    telemetry_every: int = 0
    """Append a line of running figures to ``telemetry.jsonl`` every this many tracked frames (frames, keyframes,
    backend solve seconds, every process's private memory, the keyframe buffer's bytes; ``app/telemetry.py``);
    multiprocess runs only, 0 = off."""

    def __post_init__(self) -> None:
        if self.conf_threshold < 0:
            raise ConfigError(f"output.conf_threshold must be >= 0, got {self.conf_threshold}")
        if self.telemetry_every < 0:
            raise ConfigError(f"output.telemetry_every must be >= 0 (0 = off), got {self.telemetry_every}")



@dataclass
class RunConfig:
    """Everything one ``online3r-app`` run needs: the components' sections, composed."""

    source: SourceConfig = field(default_factory=SourceConfig)
    """Input (ingestion)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Network / predictor (tracker, backend, tuner)."""
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    """Tracking: matching, Sim(3) tracking, fusion, keyframes (MASt3R-SLAM's defaults; the CPU speed options of
    README "Speed" are set here)."""
    backend: BackendConfig = field(default_factory=BackendConfig)
    """Global optimisation, keyframe graph, retrieval, relocalisation."""
    tuning: TuningConfig = field(default_factory=TuningConfig)
    """Prompt tuning."""
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
    """Viewer."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Processes and transport."""
    output: OutputConfig = field(default_factory=OutputConfig)
    """Outputs."""
    calibrated: bool | None = None
    """Calibrated mode (``--calibrated``; ``--uncalibrated`` for false): known intrinsics (the source's or
    ``--calib``) in tracking and in the backend's global solve and relocalisation (pixel + log-depth residuals);
    sets ``frontend.use_calib`` and ``backend.solver.use_calib``. Null (not given): calibrated for ``--demo`` (its
    sequence ships its intrinsics), uncalibrated for any other input, as the paper."""
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    """Logging level: DEBUG, INFO, WARNING, ERROR."""

    def __post_init__(self) -> None:
        self._derive()

    def _derive(self) -> None:
        calibrated = bool(self.calibrated)  # null until resolved: uncalibrated
        if self.frontend.use_calib != calibrated:
            self.frontend = replace(self.frontend, use_calib=calibrated)
        if self.backend.solver.use_calib != calibrated:
            self.backend = replace(self.backend, solver=replace(self.backend.solver, use_calib=calibrated))

    def validate(self) -> RunConfig:
        """Check the settings that span sections (each section checked its own); raises :class:`ConfigError`.
        Returns self."""
        self._derive()
        self.source.kind()
        r = self.runtime
        if r.remote_roles and r.single_process:
            raise ConfigError("--remote workers cannot join a --single-process run")
        if self.source.realtime and r.single_process:
            raise ConfigError("--realtime paces the input and drops frames; --single-process runs deterministically "
                              "without pacing: use one of them")
        if r.remote_roles and r.bus != "tcp":
            raise ConfigError("remote workers need the tcp bus: add --bus tcp (and --bus-host 0.0.0.0 to accept "
                              "other machines)")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain nested data (YAML, ``summary.json``, the remote workers' Hello), without the derived leaves."""
        d = to_plain(self)
        for path in DERIVED:
            *parents, last = path.split(".")
            node = d
            for p in parents:
                node = node[p]
            node.pop(last, None)
        return d

    def leaves(self) -> dict[str, Any]:
        """Every leaf by dotted path (derived leaves included)."""
        return leaves(self)


def config_from_dict(data: dict[str, Any] | None, *, base: RunConfig | None = None) -> RunConfig:
    """A RunConfig from nested plain data on top of ``base`` (default: the defaults); unknown keys, wrong types and
    bad values raise :class:`ConfigError` naming the dotted path."""
    cfg = from_plain(base if base is not None else RunConfig, data or {}, derived=DERIVED)
    cfg._derive()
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
    try:
        return config_from_dict(data or {})
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def config_yaml(cfg: RunConfig) -> str:
    """``cfg`` as YAML that :func:`load_config` reads back (``--print-config``)."""
    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)


def save_config(cfg: RunConfig, path: str | Path) -> None:
    """Write ``cfg`` as YAML (loadable with :func:`load_config`)."""
    Path(path).write_text(config_yaml(cfg))


__all__ = ["DERIVED", "PREDICTORS", "THREAD_ROLES", "TUNING_MODES", "BackendConfig", "ConfigError",
           "FrontendConfig", "ModelConfig", "OutputConfig", "RunConfig", "RuntimeConfig", "SourceConfig",
           "TuningConfig", "ViewerConfig", "config_from_dict", "config_yaml", "load_config", "save_config"]
