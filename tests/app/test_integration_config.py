"""Integration settings: tuning fields reach the tuner, per-worker torch threads, --demo paths and predictor
choice, the native image size, and the one predictor builder shared by tracker and backend."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from app import demo
from app.config import ConfigError, RunConfig, RuntimeConfig, config_from_dict
from app.lifecycle import set_worker_nice, set_worker_sched, set_worker_threads
from app.run import choose_roles, resolve_inputs
from frontend.config import FrontendConfig
from frontend.ingest import plan_resize
from model.run_config import ModelConfig


def test_tuning_fields_from_yaml_reach_the_tuner_config():
    cfg = config_from_dict({"source": {"demo": True}, "tuning": {"mode": "local", "lam": 0.25, "lr": 3e-4,
                                                                 "iters_per_keyframe": 5, "backlog": "fifo",
                                                                 "max_backlog": 2}}).validate()
    t = cfg.tuning  # the tuner's own TuningConfig: one class, one set of defaults
    assert (t.mode, t.lam, t.lr, t.iters_per_keyframe, t.backlog, t.max_backlog) == ("local", 0.25, 3e-4, 5,
                                                                                        "fifo", 2)
    from tuner.config import TuningConfig

    assert type(t) is TuningConfig and RunConfig().tuning == TuningConfig()


@pytest.mark.parametrize(("section", "needle"), [
    ({"lam": 1.5}, "tuning.lam"), ({"lr": 0.0}, "tuning.lr"), ({"iters_per_keyframe": 0}, "iters_per_keyframe"),
    ({"backlog": "lifo"}, "'tuning.backlog' must be 'newest' or 'fifo'"), ({"max_backlog": 0}, "max_backlog")])
def test_bad_tuning_fields_are_config_errors(section, needle):
    with pytest.raises(ConfigError, match=needle):
        config_from_dict({"source": {"demo": True}, "tuning": section}).validate()


def test_thread_defaults_and_resolution(monkeypatch):
    r = RunConfig().runtime
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    # a 2-core machine: the tracker process gets one thread (the backend and the tuner have one each) ...
    assert r.threads_for("tracker") == 1
    # ... a single process, whose components run in turn, gets both
    assert r.threads_for("tracker", single_process=True) == 2
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    assert r.threads_for("tracker") == 14 and r.threads_for("tracker", single_process=True) == 16
    assert RuntimeConfig(tuner_threads=4).threads_for("tracker") == 11
    assert RuntimeConfig(tuner_threads=0).threads_for("tracker") == 1  # the tuner takes every core
    assert RuntimeConfig(tracker_threads=3).threads_for("tracker") == 3
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert r.threads_for("tracker") == 1
    assert r.threads_for("backend") == r.threads_for("tuner") == r.threads_for("viewer") == 1
    assert RuntimeConfig(tuner_threads=3).threads_for("tuner") == 3
    assert r.threads_for("unknown-role") == 1
    with pytest.raises(ConfigError, match="backend_threads"):
        config_from_dict({"source": {"demo": True}, "runtime": {"backend_threads": -1}}).validate()


def test_set_worker_threads_applies_the_config():
    before = torch.get_num_threads()
    try:
        assert set_worker_threads("tuner", RuntimeConfig(tuner_threads=1)) == 1
        assert torch.get_num_threads() == 1
        assert set_worker_threads("backend", RuntimeConfig(backend_threads=2)) == 2
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _niceness_in_child(role: str, runtime: RuntimeConfig) -> tuple[int, int]:
    """(niceness before, niceness reported by set_worker_nice) of a forked child process that applies it."""
    import multiprocessing as mp  # lazy: only this test forks

    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()

    def body() -> None:
        before = os.nice(0)
        got = set_worker_nice(role, runtime)
        child.send((before, got, os.nice(0)))

    p = ctx.Process(target=body)
    p.start()
    before, got, now = parent.recv()
    p.join(10)
    assert p.exitcode == 0
    assert got == now
    return before, now


def test_set_worker_nice_lowers_the_priority_of_that_process_only():
    ours = os.nice(0)
    before, now = _niceness_in_child("tuner", RuntimeConfig())
    assert now - before == min(10, 19 - before)  # the default runtime.tuner_nice is 10
    before, now = _niceness_in_child("tuner", RuntimeConfig(tuner_nice=3))
    assert now - before == min(3, 19 - before)
    before, now = _niceness_in_child("backend", RuntimeConfig(backend_nice=5, tuner_nice=0))
    assert now - before == min(5, 19 - before)
    assert _niceness_in_child("tuner", RuntimeConfig(tuner_nice=0)) == (ours, ours)
    assert _niceness_in_child("tracker", RuntimeConfig(tuner_nice=7, backend_nice=7)) == (ours, ours)
    assert os.nice(0) == ours  # the parent's priority is untouched
    with pytest.raises(ConfigError, match="tuner_nice"):
        config_from_dict({"source": {"demo": True}, "runtime": {"tuner_nice": 20}}).validate()
    with pytest.raises(ConfigError, match="backend_nice"):
        config_from_dict({"source": {"demo": True}, "runtime": {"backend_nice": -1}}).validate()


def test_demo_points_at_the_bundled_files():
    assert demo.DEMO_SEQUENCE.name == "demo_sequence" and demo.DEMO_SEQUENCE.parent.name == "app"
    assert demo.DEMO_CHECKPOINT.parts[-3:] == ("model", "weights", "demo.safetensors")
    if demo.demo_sequence() is not None:
        assert (demo.DEMO_SEQUENCE / "rgb.txt").is_file()


def test_demo_uses_the_oracle_until_the_network_tracks(tmp_path, monkeypatch):
    ck = tmp_path / "demo.safetensors"
    ck.write_bytes(b"x")
    monkeypatch.setattr(demo, "DEMO_CHECKPOINT", ck)
    monkeypatch.setattr(demo, "DEMO_SEQUENCE", tmp_path)
    monkeypatch.setattr(demo, "DEMO_NETWORK_TRACKS", False)
    cfg = config_from_dict({"source": {"demo": True}})
    notes = resolve_inputs(cfg)
    assert cfg.model.predictor == "oracle" and any("not trained well enough" in n for n in notes)
    assert cfg.model.image_size == 0 and cfg.source.dataset == str(tmp_path)
    # the oracle and no --tuning: tuning off, said in the notes; the tuner is not started
    assert cfg.tuning.mode == "off" and any("tuning is off by default with the oracle" in n for n in notes)
    roles, _ = choose_roles(cfg)
    assert "tuner" not in roles
    # an explicit --tuning wins
    cfg = config_from_dict({"source": {"demo": True}, "tuning": {"mode": "full"}})
    notes = resolve_inputs(cfg)
    assert cfg.tuning.mode == "full" and not any("tuning is off" in n for n in notes)
    roles, notes = choose_roles(cfg)
    assert "tuner" in roles and any("oracle tracker itself does not use the prompt" in n for n in notes)


@pytest.mark.parametrize("predictor,tuning,expected", [
    ("oracle", None, "off"), ("oracle", "local", "local"), ("network", None, "full"), ("network", "off", "off"),
])
def test_default_tuning_follows_the_predictor(tmp_path, predictor, tuning, expected):
    data = {"source": {"dataset": str(tmp_path)}, "model": {"predictor": predictor}}
    if tuning is not None:
        data["tuning"] = {"mode": tuning}
    cfg = config_from_dict(data)
    if predictor == "network":
        cfg.model.checkpoint = str(demo.DEMO_CHECKPOINT)
    resolve_inputs(cfg)
    assert cfg.tuning.mode == expected


def test_image_size_default_and_native_plan(tmp_path):
    cfg = config_from_dict({"source": {"dataset": str(tmp_path)}, "model": {"predictor": "oracle"}})
    assert cfg.model.image_size is None
    resolve_inputs(cfg)
    assert cfg.model.image_size == 512  # not the demo: MASt3R's size
    p = plan_resize(130, 100, size=0)
    assert p.resized == (130, 100) and p.crop == (1, 2, 128, 96)
    assert plan_resize(128, 96, size=0).crop == (0, 0, 128, 96)
    with pytest.raises(ConfigError, match="224 or 512"):
        config_from_dict({"source": {"demo": True}, "model": {"image_size": 300}}).validate()


def test_make_predictor_builds_the_oracle_and_the_network():
    from frontend.network import NetworkPredictor, make_predictor
    from frontend.predictor import OraclePredictor
    from geometry.camera import Intrinsics

    K = Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
    assert isinstance(make_predictor(ModelConfig(predictor="oracle"), K, output_device="cpu"), OraclePredictor)
    with pytest.raises(ValueError, match="intrinsics"):
        make_predictor(ModelConfig(predictor="oracle"), None, output_device="cpu")
    with pytest.raises(ValueError, match="checkpoint"):
        make_predictor(ModelConfig(predictor="network", checkpoint=None), K, output_device="cpu")
    if demo.demo_checkpoint() is None:
        pytest.skip("bundled demo network not installed")
    cfg = ModelConfig(predictor="network", checkpoint=str(demo.demo_checkpoint()), device="cpu")
    p = make_predictor(cfg, K, output_device="cpu")
    assert isinstance(p, NetworkPredictor) and p.prompt_version == 0
    assert p.prompt.shape == p.net.new_prompt().shape and float(p.prompt.abs().sum()) == 0.0


def test_backend_worker_uses_the_shared_builder():
    from backend.worker import _predictor_factory
    from frontend.predictor import OraclePredictor
    from geometry.camera import Intrinsics

    make = _predictor_factory(ModelConfig(predictor="oracle"))
    assert isinstance(make(Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)), OraclePredictor)


def test_prompt_swap_drops_the_network_feature_cache():
    if demo.demo_checkpoint() is None:
        pytest.skip("bundled demo network not installed")
    from frontend.network import load_network, make_predictor
    from frontend.worker import FrontendFrameTracker, _TimedPredictor

    cfg = ModelConfig(predictor="network", checkpoint=str(demo.demo_checkpoint()), device="cpu")
    network = load_network(cfg)
    fft = FrontendFrameTracker(model=cfg, frontend=FrontendConfig(), network=network)
    fft.predictor = _TimedPredictor(make_predictor(cfg, None, network=network, output_device="cpu"))
    inner = fft.predictor.inner
    inner._cache[7] = object()  # features of frame 7 under prompt version 0
    new = np.full(tuple(network[1].shape), 0.5, np.float32)
    fft.set_prompt(new, 3)
    assert len(inner._cache) == 0 and inner.prompt_version == 3
    assert torch.equal(inner.prompt, torch.from_numpy(new))


def test_tracker_starts_from_the_tuners_prompt_shape():
    """``tuning.n_tokens`` sets the tracker's zero prompt too (before, the tracker always made 32 tokens and then
    refused every prompt of a tuner configured otherwise as 'of another shape')."""
    if demo.demo_checkpoint() is None:
        pytest.skip("bundled demo network not installed")
    from dataclasses import replace

    from app.config import RunConfig
    from frontend.worker import build_frame_tracker

    cfg = RunConfig()
    cfg.model = ModelConfig(predictor="network", checkpoint=str(demo.demo_checkpoint()), device="cpu")
    cfg.tuning = replace(cfg.tuning, n_tokens=4)
    _, info = build_frame_tracker(cfg)
    prompt, version = info["initial_prompt"]
    assert prompt.shape[1] == 4 and version == 0 and info["prompt_tokens"] == 4
    cfg.tuning = replace(cfg.tuning, n_tokens=None)  # unset: the network's own count, as the tuner's
    _, info = build_frame_tracker(cfg)
    assert info["prompt_tokens"] == 2


def _sched_in_child(role: str, runtime: RuntimeConfig, *, refuse: bool = False) -> tuple[str, str, int, str]:
    """(returned class, the tuner summary's ``sched_policy``, niceness, the class the kernel reports) of a forked
    child after ``set_worker_nice`` and ``set_worker_sched``; ``refuse``: the system refuses SCHED_IDLE."""
    import multiprocessing as mp  # lazy: only this test forks

    from ipc.worker_link import sched_policy
    from tests.tuner.tuner_toynet import ToyNet
    from tuner.config import TuningConfig
    from tuner.tuner import PromptTuner
    from tuner.worker import TunerNode

    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()

    def body() -> None:
        if refuse:
            def no(*args: object) -> None:
                raise PermissionError("refused")
            os.sched_setscheduler = no  # the child's own os module
        set_worker_nice(role, runtime)
        got = set_worker_sched(role, runtime)
        node = TunerNode(PromptTuner(ToyNet(), config=TuningConfig(n_tokens=4)))
        child.send((got, node.summary()["sched_policy"], os.nice(0), sched_policy()))

    p = ctx.Process(target=body)
    p.start()
    out = parent.recv()
    p.join(10)
    assert p.exitcode == 0
    return out


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_the_tuner_runs_at_sched_idle_and_reports_it_in_its_summary():
    assert _sched_in_child("tuner", RuntimeConfig(tuner_sched="idle"))[:2] == ("idle", "idle")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the parent is untouched
    assert _sched_in_child("tuner", RuntimeConfig())[:2] == ("normal", "normal")  # the default
    assert _sched_in_child("backend", RuntimeConfig(tuner_sched="idle"))[0] == "normal"  # the tuner's setting only
    got, reported, nice, _ = _sched_in_child("tuner", RuntimeConfig(tuner_sched="idle", tuner_nice=2), refuse=True)
    assert (got, reported, nice) == ("normal", "normal", 19)  # refused: niceness 19 instead
    with pytest.raises(ConfigError, match="tuner_sched"):
        config_from_dict({"source": {"demo": True}, "runtime": {"tuner_sched": "realtime"}}).validate()
