"""Run config: defaults a new user wants, YAML round trip, strict keys, validation messages."""

from __future__ import annotations

import dataclasses

import pytest

from app.cli import build_parser, config_from_args
from app.config import ConfigError, RunConfig, config_from_dict, load_config, save_config


def test_defaults():
    cfg = RunConfig()
    assert cfg.viewer.enabled and cfg.viewer.host == "127.0.0.1"
    assert cfg.tuning.mode == "auto" and cfg.output.out is None and cfg.runtime.bus == "ipc"
    assert cfg.runtime.bus_host == "127.0.0.1"
    assert cfg.runtime.stall_timeout_s == 10.0


def test_yaml_round_trip(tmp_path):
    cfg = RunConfig()
    cfg.source.video = "a.mp4"
    cfg.tuning = dataclasses.replace(cfg.tuning, mode="local")
    cfg.runtime.queue_size = 3
    save_config(cfg, tmp_path / "c.yaml")
    back = load_config(tmp_path / "c.yaml")
    assert back == cfg


def test_unknown_and_mistyped_keys_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown config key 'tuning.mdoe'"):
        config_from_dict({"tuning": {"mdoe": "off"}})
    with pytest.raises(ConfigError, match="must be int"):
        config_from_dict({"runtime": {"queue_size": "many"}})
    (tmp_path / "bad.yaml").write_text("source: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "none.yaml")
    assert config_from_dict({"runtime": {"heartbeat_s": 1}}).runtime.heartbeat_s == 1.0


@pytest.mark.parametrize("data,needle", [
    ({}, "exactly one input"),
    ({"source": {"video": "a", "camera": 0}}, "exactly one input"),
    ({"source": {"video": "a"}, "tuning": {"mode": "x"}}, "'tuning.mode' must be 'auto' or"),
    ({"source": {"video": "a"}, "runtime": {"remote_roles": ["tuner"]}}, "tcp bus"),
    ({"source": {"video": "a"}, "runtime": {"remote_roles": ["backend"]}}, "tuner and"),
    ({"source": {"video": "a"}, "model": {"image_size": 300}}, "model.image_size: .*224 or 512"),
])
def test_validation(data, needle):
    with pytest.raises(ConfigError, match=needle):
        config_from_dict(data).validate()


def test_flags_override_yaml(tmp_path):
    (tmp_path / "c.yaml").write_text("tuning: {mode: local}\nviewer: {port: 9000}\nsource: {stride: 3}\n")
    args = build_parser().parse_args(["--video", "v.mp4", "--config", str(tmp_path / "c.yaml"), "--stride", "2",
                                      "--no-viewer"])
    cfg = config_from_args(args)
    assert cfg.source.video == "v.mp4" and cfg.source.stride == 2 and cfg.tuning.mode == "local"
    assert cfg.viewer.port == 9000 and cfg.viewer.enabled is False
    assert cfg.calibrated is None  # not given: resolved by the run (uncalibrated for a video)
    cfg2 = config_from_args(build_parser().parse_args(["--demo", "--calib", "k.yaml"]))
    assert cfg2.source.demo and cfg2.calibrated
    assert config_from_args(build_parser().parse_args(["--demo", "--uncalibrated"])).calibrated is False
    with pytest.raises(ConfigError, match="--uncalibrated"):
        config_from_args(build_parser().parse_args(["--demo", "--calib", "k.yaml", "--uncalibrated"]))
    with pytest.raises(SystemExit):  # one or the other
        build_parser().parse_args(["--demo", "--calibrated", "--uncalibrated"])


def test_numbers_yaml_reads_as_strings_are_numbers(tmp_path):
    """YAML 1.1 reads ``1e-5`` (no dot) and ``inf`` as strings; a float field takes them as numbers, from a flag
    and from a file, and still refuses a word."""
    cfg = config_from_args(build_parser().parse_args(["--demo", "--tuning.lr", "1e-5", "--tuning.max_grad_norm",
                                                      "inf"]))
    assert cfg.tuning.lr == 1e-5 and cfg.tuning.max_grad_norm == float("inf")
    (tmp_path / "c.yaml").write_text("tuning: {lr: 3e-4}\n")
    assert load_config(tmp_path / "c.yaml").tuning.lr == 3e-4
    with pytest.raises(ConfigError, match="tuning.lr.*must be float"):
        config_from_dict({"tuning": {"lr": "fast"}})


def test_words_yaml_reads_as_booleans_are_choices(tmp_path):
    """YAML 1.1 reads ``off`` as False: ``--tuning.mode off`` (and ``mode: off`` in a file) is the mode ``off``; a
    boolean that no choice spells is still refused."""
    cfg = config_from_args(build_parser().parse_args(["--demo", "--tuning.mode", "off"]))
    assert cfg.tuning.mode == "off"
    (tmp_path / "c.yaml").write_text("tuning: {mode: off}\n")
    assert load_config(tmp_path / "c.yaml").tuning.mode == "off"
    with pytest.raises(ConfigError, match="tuning.mode.*got True"):
        config_from_dict({"tuning": {"mode": True}})
    with pytest.raises(ConfigError, match="step_control"):
        config_from_dict({"backend": {"solver": {"step_control": False}}})


@pytest.mark.parametrize(("argv", "calibrated"), [
    (["--demo"], True), (["--demo", "--uncalibrated"], False), (["--demo", "--calibrated"], True),
    (["--video", "v.mp4"], False), (["--video", "v.mp4", "--calibrated"], True)])
def test_the_demo_is_calibrated_unless_told_otherwise(argv, calibrated, monkeypatch):
    from app import demo
    from app.run import resolve_inputs

    monkeypatch.setattr("app.run.check_file", lambda *a, **k: None)
    cfg = config_from_args(build_parser().parse_args([*argv, "--predictor", "oracle"]))
    notes = resolve_inputs(cfg)
    assert cfg.calibrated is calibrated
    assert cfg.frontend.use_calib is calibrated and cfg.backend.solver.use_calib is calibrated
    said = any("calibrated mode" in n for n in notes)
    assert said == (argv == ["--demo"])  # the demo says it, first
    if said:
        assert notes[0].startswith("demo: calibrated mode") and "--uncalibrated" in notes[0]
        assert demo.demo_sequence() is not None


def test_help_explains_every_flag(capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--video", "--dataset", "--dataset-format", "--camera", "--demo", "--checkpoint", "--calib",
                 "--tuning", "--prompt", "--predictor", "--no-viewer", "--viewer-host", "--viewer-port", "--out",
                 "--single-process", "--max-frames", "--stride", "--device", "--config", "--realtime",
                 "exit codes"):
        assert flag in text, flag


def test_frontend_overrides_from_yaml_reach_the_tracker_config(tmp_path):
    (tmp_path / "c.yaml").write_text("source: {video: a.mp4}\nfrontend:\n  matching: {radius: 1}\n"
                                     "  tracking: {subsample: 2}\ncalibrated: true\n")
    cfg = load_config(tmp_path / "c.yaml").validate()
    fe = cfg.frontend
    assert fe.matching.radius == 1 and fe.tracking.subsample == 2 and fe.use_calib
    assert cfg.backend.solver.use_calib
    assert RunConfig().frontend.matching.resolved().radius == 3  # MASt3R-SLAM's default (unset: the network's)


@pytest.mark.parametrize("section,values,needle", [
    ("matching", {"radious": 1}, "frontend.matching"),
    ("tracking", {"subsample": 0}, "frontend.tracking"),
])
def test_bad_frontend_overrides_are_config_errors(section, values, needle):
    with pytest.raises(ConfigError, match=needle):
        config_from_dict({"source": {"video": "a.mp4"}, "frontend": {section: values}})
