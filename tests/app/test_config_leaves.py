"""Every leaf of the run-config tree reaches the worker that reads it, from a YAML file and from the command line, in
both run modes; a leaf nobody receives fails the test.

The YAML sets every leaf to a value other than its default (``_mutated``, overrides in ``VALUES``); the leaves that
cannot be varied in one cheap run are listed in ``NOT_VARIED`` with the reason. A new config field that is in
neither fails :func:`test_every_leaf_is_varied_or_explained`. The run uses the test doubles (``app_doubles``), which
report in their Ready info (``summary.json`` ``worker_info``) the typed sections their real counterparts read, the
torch threads and the log level they were started with; ingestion is the real one. The doubles' tracker never
matches, so the ``frontend.matching`` kernel leaves are only carried here (nothing is compiled); that a leaf takes
effect in each real worker, and that the real backend matches with the tracker's kernels, is
tests/app/test_real_workers.py's run.
"""

from __future__ import annotations

import math
import os
import typing
from pathlib import Path

import pytest
import torch
import yaml

from app import demo
from app.cli import build_parser, config_from_args, tree_flags
from app.config import DERIVED, ConfigError, RunConfig, config_from_dict, load_config
from ipc.config import leaf_specs
from model.prompt_io import save_prompt
from model.prompt_version import PromptVersion
from tests.app.helpers import run_app, summary

DOUBLES = {r: "tests.app.app_doubles" for r in ("tracker", "backend", "tuner", "viewer")}

NOT_VARIED = {
    "source.video": "one input per run: the run reads source.dataset",
    "source.camera": "one input per run: the run reads source.dataset",
    "source.demo": "one input per run: the run reads source.dataset",
    "source.realtime": "live pacing drops frames; refused with --single-process (test below), covered by "
                       "tests/app/test_ingest.py",
    "source.fps": "used only with source.realtime",
    "viewer.enabled": "False removes the viewer from the run (the roles in summary.json, test below)",
    "viewer.wait_for_browser_s": "holds the start for a browser (tests/app/test_runtime_wait.py)",
    "viewer.keep": "read by the app after the run: serving until Ctrl-C (tests/app/test_viewer_keep.py)",
    "runtime.single_process": "the run mode: the test runs both",
    "runtime.bus": "tcp: tests/app/test_remote.py",
    "runtime.bus_host": "binding another interface would expose the test's bus",
    "runtime.bus_port": "used with the tcp bus only",
    "runtime.bus_keys": "used with the tcp bus only (tests/app/test_bus_auth.py, tests/app/test_remote.py)",
    "runtime.bus_insecure": "used with the tcp bus only (tests/app/test_bus_auth.py)",
    "runtime.remote_roles": "needs workers on another machine (tests/app/test_remote.py)",
    "model.tf32": "acts on CUDA devices only: tests/app/test_gpu_path.py (fake CUDA)",
}
"""Leaves the run below keeps at their defaults, and why."""

VALUES: dict[str, typing.Any] = {
    "source.dataset_format": "tum",
    "source.max_frames": 8,
    "source.stride": 2,
    "model.predictor": "oracle",
    "model.device": "cpu",
    "model.image_size": 0,
    "tuning.mode": "local",
    "tuning.lam": 0.25,
    "tuning.autocast": "bfloat16",
    "tuning.checkpointing": True,
    "tuning.target": "ground_truth",
    "tuning.hold_weight": 0.5,
    "tuning.scale_hold_weight": 0.25,
    "tuning.gate": True,
    "tuning.gate_tolerance": 0.05,
    "frontend.matching.refine_compile": "inductor",
    "frontend.matching.match_compile": "inductor",
    "frontend.tracking.min_match_frac": 0.1,
    "backend.solver.window": 3,
    "backend.solver.loop_pass": True,
    "backend.solver.loop_max_iters": 5,
    "runtime.tracker_threads": 1,
    "runtime.backend_threads": 2,
    "runtime.worker_modules": DOUBLES,
    "runtime.startup_timeout_s": 120.0,
    "runtime.stop_timeout_s": 30.0,
    "runtime.worker_timeout_s": 200.0,
    "output.keyframe_files": False,
    "log_level": "DEBUG",
    "calibrated": True,
}
"""Values chosen by hand (the rest: :func:`_mutated`)."""

MULTIPROCESS_ONLY = ("runtime.queue_size", "runtime.heartbeat_s", "runtime.worker_timeout_s",
                     "runtime.startup_timeout_s", "runtime.stop_timeout_s", "runtime.backend_threads",
                     "runtime.tuner_threads", "runtime.viewer_threads", "runtime.ingest_threads",
                     "runtime.tuner_nice", "runtime.backend_nice", "runtime.tuner_sched")
"""Process settings that do not apply to ``--single-process`` (one process, no bus): checked in the multiprocess
run only."""

READERS = {"source": ["ingest"], "model": ["tracker", "backend", "tuner"], "frontend": ["tracker"],
           "backend": ["backend"], "tuning": ["tuner"], "viewer": ["viewer"],
           "runtime": ["ingest", "tracker", "backend", "tuner", "viewer"]}
"""Which workers read each section (the app reads every leaf; ``output``, ``log_level`` and ``calibrated`` are
checked by their effect below)."""


def _mutated(path: str, default: typing.Any, tp: typing.Any) -> typing.Any:
    """A valid value other than ``default`` for the leaf ``path`` of type ``tp``."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) is typing.Literal:
        return next(a for a in args if a != default)
    if type(None) in args and default is None:
        tp = next(a for a in args if a is not type(None))
        return {int: 7, float: 0.5, str: "x"}.get(tp, 7)
    if isinstance(default, bool):
        return not default
    if isinstance(default, int):
        return default + 1
    if isinstance(default, float):
        if default == 0.0:
            return 0.25
        if math.isinf(default):
            return 1e6 if default > 0 else -1e6
        return default * 0.5 if abs(default) >= 1 else default * 2
    if isinstance(default, (tuple, list)) and all(isinstance(v, float) for v in default):
        return [v * 0.99 for v in default]
    raise AssertionError(f"no rule to vary {path} ({tp}, default {default!r}): add it to VALUES or NOT_VARIED")


def _types(obj: typing.Any, prefix: str = "") -> dict[str, typing.Any]:
    import dataclasses

    hints = typing.get_type_hints(type(obj))
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        p = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v):
            out.update(_types(v, p + "."))
        else:
            out[p] = hints[f.name]
    return out


def _nested(flat: dict[str, typing.Any]) -> dict[str, typing.Any]:
    out: dict[str, typing.Any] = {}
    for path, v in flat.items():
        *parents, last = path.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = v
    return out


def _same(got: typing.Any, expect: typing.Any) -> bool:
    """Equal, paths compared resolved, tuples as lists."""
    if isinstance(expect, tuple):
        expect = list(expect)
    if isinstance(got, str) and isinstance(expect, str) and "/" in expect:
        return Path(got).resolve() == Path(expect).resolve()
    return got == expect


def _get(tree: dict, path: str) -> typing.Any:
    node = tree
    for p in path.split("."):
        node = node[p]
    return node


def _varied_config(tmp_path: Path, seq: Path) -> tuple[dict[str, typing.Any], Path]:
    defaults = RunConfig().leaves()
    types = _types(RunConfig())
    prompt = tmp_path / "prompt.safetensors"  # a valid prompt file (the app checks it before anything starts)
    save_prompt(prompt, PromptVersion(version=0, prompt=torch.zeros(2, 2, 8)))
    flat = {"source.dataset": str(seq), "source.calib": str(seq / "calibration.yaml"),
            "model.checkpoint": str(demo.demo_checkpoint()), "model.prompt": str(prompt),
            "output.out": str(tmp_path / "out"), "viewer.host": "localhost", **VALUES}
    for path, default in defaults.items():
        if path in flat or path in NOT_VARIED or path in DERIVED:
            continue
        flat[path] = _mutated(path, default, types[path])
    path = tmp_path / "all-leaves.yaml"
    path.write_text(yaml.safe_dump(_nested(flat), sort_keys=False))
    return flat, path


@pytest.fixture
def demo_seq():
    if demo.demo_sequence() is None or demo.demo_checkpoint() is None:
        pytest.skip("the bundled demo sequence or network is not installed")
    return demo.demo_sequence()


def test_every_leaf_is_varied_or_explained(tmp_path, demo_seq):
    flat, path = _varied_config(tmp_path, demo_seq)
    leaves = set(RunConfig().leaves())
    assert set(flat) | set(NOT_VARIED) | set(DERIVED) == leaves
    assert not set(NOT_VARIED) & set(flat)
    cfg = load_config(path).validate()  # every varied value is valid
    got = cfg.leaves()
    defaults = RunConfig().leaves()
    for p, v in flat.items():
        assert got[p] != defaults[p], f"{p} is not varied"
        assert got[p] == (list(v) if isinstance(v, tuple) else v), p
    assert got["frontend.use_calib"] is True and got["backend.solver.use_calib"] is True


@pytest.mark.slow
@pytest.mark.parametrize("single", [False, True], ids=["multiprocess", "single-process"])
def test_every_leaf_reaches_its_worker(tmp_path, demo_seq, single, capfd):
    flat, path = _varied_config(tmp_path, demo_seq)
    if single:
        flat = {k: v for k, v in flat.items() if k not in MULTIPROCESS_ONLY}
    args = ["--config", str(path)] + (["--single-process"] if single else [])
    assert run_app(args) == 0, capfd.readouterr().err
    out = Path(flat["output.out"])
    s = summary(out)
    info = s["worker_info"]
    assert set(info) >= {"tracker", "backend", "tuner", "viewer", *([] if single else ["ingest"])}
    seen: dict[str, list[str]] = {}
    for leaf, value in flat.items():
        assert _same(_get(s["config"], leaf), value), f"{leaf}: the app's config has {_get(s['config'], leaf)!r}"
        for role in READERS.get(leaf.split(".")[0], []):
            got = _get(info[role]["config"], leaf)
            assert _same(got, value), f"{leaf} reached the {role} as {got!r}; the YAML says {value!r}"
            seen.setdefault(leaf, []).append(role)
    for leaf in flat:
        if leaf.split(".")[0] in READERS:
            assert seen.get(leaf), f"{leaf}: no worker received it"
    # the effects of the leaves the app reads
    assert not (out / "keyframes").exists()  # output.keyframe_files: false
    if not single:  # output.telemetry_every (1 here): a line per tracked frame, multiprocess runs only
        assert len((out / "telemetry.jsonl").read_text().splitlines()) == s["frames"]
    for role in ("tracker", "backend", "tuner", "viewer"):
        assert info[role]["log_level"] == "DEBUG"
    assert info["tracker"]["config"]["frontend"]["use_calib"] is True  # calibrated
    assert info["backend"]["config"]["backend"]["solver"]["use_calib"] is True
    # the backend is handed the run's matcher settings (frontend.matching), as the tracker is (the doubles echo what
    # they were handed; the real backend's use of them: tests/app/test_real_workers.py)
    assert info["backend"]["config"]["matching"] == info["tracker"]["config"]["frontend"]["matching"]
    assert info["tracker"]["threads"] == 1
    if not single:
        assert info["backend"]["threads"] == 2
        assert info["backend"]["heartbeat_s"] == flat["runtime.heartbeat_s"]
        # runtime.<role>_nice: the worker processes run at that much more niceness than the tracker
        assert info["tuner"]["nice"] - info["tracker"]["nice"] == flat["runtime.tuner_nice"]
        assert info["backend"]["nice"] - info["tracker"]["nice"] == flat["runtime.backend_nice"]
        # runtime.tuner_sched: the tuner process runs in that scheduling class (SCHED_IDLE on Linux), the others not
        if hasattr(os, "SCHED_IDLE"):
            assert info["tuner"]["sched_policy"] == flat["runtime.tuner_sched"] == "idle"
            assert info["tracker"]["sched_policy"] == info["backend"]["sched_policy"] == "normal"


CLI_FLAGS = [
    (["--video", "v.mp4"], "source.video", "v.mp4"),
    (["--dataset", "d"], "source.dataset", "d"),
    (["--dataset", "d", "--dataset-format", "tum"], "source.dataset_format", "tum"),
    (["--camera", "2"], "source.camera", 2),
    (["--demo"], "source.demo", True),
    (["--demo", "--max-frames", "5"], "source.max_frames", 5),
    (["--demo", "--stride", "3"], "source.stride", 3),
    (["--demo", "--realtime"], "source.realtime", True),
    (["--demo", "--calib", "k.yaml"], "source.calib", "k.yaml"),
    (["--demo", "--calib", "k.yaml"], "calibrated", True),
    (["--demo", "--calibrated"], "calibrated", True),
    (["--demo", "--uncalibrated"], "calibrated", False),
    (["--demo", "--checkpoint", "c.pth"], "model.checkpoint", "c.pth"),
    (["--demo", "--image-size", "224"], "model.image_size", 224),
    (["--demo", "--predictor", "oracle"], "model.predictor", "oracle"),
    (["--demo", "--device", "cpu"], "model.device", "cpu"),
    (["--demo", "--tuning", "global"], "tuning.mode", "global"),
    (["--demo", "--prompt", "p.safetensors"], "model.prompt", "p.safetensors"),
    (["--demo", "--no-viewer"], "viewer.enabled", False),
    (["--demo", "--viewer-host", "0.0.0.0"], "viewer.host", "0.0.0.0"),
    (["--demo", "--viewer-port", "9001"], "viewer.port", 9001),
    (["--demo", "--viewer-wait", "7"], "viewer.wait_for_browser_s", 7.0),
    (["--demo", "--viewer-keep"], "viewer.keep", True),
    (["--demo", "--no-viewer-keep"], "viewer.keep", False),
    (["--demo", "--image-size", "128"], "model.image_size", 128),
    (["--demo", "--out", "o"], "output.out", "o"),
    (["--demo", "--single-process"], "runtime.single_process", True),
    (["--demo", "--bus", "tcp"], "runtime.bus", "tcp"),
    (["--demo", "--bus-host", "0.0.0.0"], "runtime.bus_host", "0.0.0.0"),
    (["--demo", "--bus-port", "6000"], "runtime.bus_port", 6000),
    (["--demo", "--bus", "tcp", "--bus-keys", "run"], "runtime.bus_keys", "run"),
    (["--demo", "--bus", "tcp", "--bus-insecure"], "runtime.bus_insecure", True),
    (["--demo", "--bus", "tcp", "--remote", "tuner"], "runtime.remote_roles", ["tuner"]),
    (["--demo", "--log-level", "DEBUG"], "log_level", "DEBUG"),
]


@pytest.mark.parametrize(("argv", "leaf", "value"), CLI_FLAGS, ids=[" ".join(a) for a, _, _ in CLI_FLAGS])
def test_every_flag_sets_its_leaf(argv, leaf, value):
    cfg = config_from_args(build_parser().parse_args(argv))
    assert cfg.leaves()[leaf] == value
    assert RunConfig().leaves()[leaf] != value  # the flag changed it


def test_every_flag_of_the_parser_is_in_the_table():
    generated = {o for opts in tree_flags().values() for o in opts}
    flags = {o for a in build_parser()._actions for o in a.option_strings if o.startswith("--")} - generated
    covered = {f for argv, _, _ in CLI_FLAGS for f in argv if f.startswith("--")}
    assert flags - covered == {"--help", "--config", "--print-config"}


def test_every_leaf_has_a_documented_generated_flag_that_sets_it(tmp_path, demo_seq):
    """The CLI is generated from the tree: one flag per settable leaf (both spellings), help = the field's
    docstring, the value (YAML syntax) validated like the YAML file's."""
    flat, _ = _varied_config(tmp_path, demo_seq)
    flags = tree_flags()
    specs = leaf_specs(RunConfig)
    assert set(flags) == {p for p in RunConfig().leaves() if p not in DERIVED and "." in p}
    for path, (_, doc) in specs.items():
        assert doc, f"{path} has no docstring"
    parser = build_parser()
    for path, opts in flags.items():
        value = flat.get(path, RunConfig().leaves()[path])
        text = value if isinstance(value, str) else yaml.safe_dump(value, default_flow_style=True).strip()
        text = text.removesuffix("\n...").strip()
        for opt in opts:
            cfg = config_from_args(parser.parse_args([opt, text]))
            assert _same(cfg.leaves()[path], value), (opt, text, cfg.leaves()[path])
    with pytest.raises(ConfigError, match="tuning.lam: "):
        config_from_args(build_parser().parse_args(["--demo", "--tuning.lam", "3"]))
    with pytest.raises(ConfigError, match="'backend.solver.max_iters' must be int"):
        config_from_args(build_parser().parse_args(["--demo", "--backend.solver.max-iters", "many"]))
    # the short flags win over the generated ones, both over --config
    (tmp_path / "c.yaml").write_text("tuning: {mode: global, lam: 0.1}\n")
    cfg = config_from_args(build_parser().parse_args(["--demo", "--config", str(tmp_path / "c.yaml"),
                                                      "--tuning.lam", "0.2", "--tuning.mode", "local",
                                                      "--tuning", "off"]))
    assert (cfg.tuning.lam, cfg.tuning.mode) == (0.2, "off")


def test_print_config_is_accepted_back_by_config(tmp_path, demo_seq, capsys):
    flat, path = _varied_config(tmp_path, demo_seq)
    from app.cli import main

    assert main(["--config", str(path), "--stride", "5", "--print-config"]) == 0
    text = capsys.readouterr().out
    (tmp_path / "printed.yaml").write_text(text)
    back = load_config(tmp_path / "printed.yaml")
    expect = config_from_dict({**yaml.safe_load(path.read_text())})
    expect.source.stride = 5
    assert back == expect
    assert "use_calib" not in text  # derived leaves follow `calibrated`


def test_realtime_is_refused_in_single_process_mode():
    from app.config import ConfigError

    with pytest.raises(ConfigError, match="realtime"):
        config_from_dict({"source": {"demo": True, "realtime": True}, "runtime": {"single_process": True}}).validate()


def test_no_viewer_leaves_the_viewer_out(tmp_path, demo_seq, capfd):
    out = tmp_path / "out"
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"runtime": {"worker_modules": DOUBLES},
                                                     "viewer": {"enabled": False}}))
    assert run_app(["--demo", "--max-frames", "3", "--single-process", "--out", str(out), "--config",
                    str(tmp_path / "c.yaml")]) == 0, capfd.readouterr().err
    assert "viewer" not in summary(out)["roles"]

