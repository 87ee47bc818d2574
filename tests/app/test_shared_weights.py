"""One copy of the frozen network for the tracker, the backend and the tuner (app/weights.py,
model/shared_weights.py): one module in a single process, one shared-memory segment across worker processes, and
results equal to those of three private copies."""

from __future__ import annotations

import pytest

from app import demo
from app.config import config_from_dict
from app.weights import load_shared, network_users
from backend.worker import _predictor_factory
from frontend.worker import build_frame_tracker
from tests.app.helpers import run_app, summary, tum_lines
from tuner.worker import build_tuner

ROLES = ["ingest", "tracker", "backend", "tuner"]


def _cfg(share: bool = True):
    ck = demo.demo_checkpoint()
    if ck is None:
        pytest.skip("the bundled demo network is not installed")
    return config_from_dict({"model": {"checkpoint": str(ck), "predictor": "network", "device": "cpu",
                                       "share_weights": share}, "tuning": {"mode": "full"}})


def _nets(cfg, weights):
    tracker, _ = build_frame_tracker(cfg, weights=weights)
    backend_net = _predictor_factory(cfg.model, weights=weights)(None).net
    tuner_net = build_tuner(model_config=cfg.model, tuning=cfg.tuning, weights=weights).net
    return tracker.network[0], backend_net, tuner_net


def test_one_process_holds_one_network_for_its_three_users():
    cfg = _cfg()
    assert network_users(cfg, ROLES) == ["tracker", "backend", "tuner"]
    weights = load_shared(cfg, ROLES, across_processes=False)
    assert weights is not None
    t, b, u = _nets(cfg, weights)
    assert t is b is u
    assert all(weights.holds(n) for n in (t, b, u))
    # without sharing each user loads its own copy (what the run did before)
    assert load_shared(_cfg(share=False), ROLES, across_processes=False) is None
    t2, b2, u2 = _nets(cfg, None)
    ptrs = [next(n.parameters()).data_ptr() for n in (t2, b2, u2)]
    assert len(set(ptrs)) == 3 and not weights.holds(t2)
    # an oracle run's tracker and backend need no network: the tuner alone loads its own
    oracle = config_from_dict({"model": {"checkpoint": cfg.model.checkpoint, "predictor": "oracle"}})
    assert network_users(oracle, ROLES) == ["tuner"] and load_shared(oracle, ROLES, across_processes=True) is None


def _base() -> list[str]:
    return ["--demo", "--checkpoint", str(_cfg().model.checkpoint), "--predictor", "network", "--tuning", "full",
            "--no-viewer", "--max-frames", "4"]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_one_shared_module_gives_the_run_of_three_private_copies(tmp_path):
    """Single-process: the trajectory with one shared module equals the one with three private copies, bit for
    bit, and the tuner ran on the shared module."""
    trajs = {}
    for share in ("false", "true"):
        out = tmp_path / f"single_{share}"
        assert run_app([*_base(), "--single-process", "--model.share_weights", share, "--out", str(out)]) == 0
        trajs[share] = (out / "trajectory.txt").read_text()
        assert summary(out)["tuning"]["steps"] >= 1
    assert len(tum_lines(tmp_path / "single_true" / "trajectory.txt")) == 4
    assert trajs["true"] == trajs["false"]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_worker_processes_use_one_shared_segment(tmp_path):
    """Multiprocess: the tracker, the backend and the tuner each report their parameters inside the app's shared
    segment (one inode, a /dev/shm file), which a private copy would not be."""
    out = tmp_path / "multi"
    assert run_app([*_base(), "--out", str(out)]) == 0
    s = summary(out)
    reports = {"tracker": s["worker_info"]["tracker"]["weights"], "tuner": s["worker_info"]["tuner"]["weights"],
               "backend": s["workers"]["backend"]["weights"]}
    inodes = {r["mapping"]["inode"] for r in reports.values()}
    assert len(inodes) == 1 and inodes != {0}, reports
    assert all(r["in_use"] for r in reports.values()), reports  # every parameter lies in that segment
    assert all(r["mapping"]["path"].startswith("/dev/shm/") for r in reports.values())
    assert s["memory"]["tracker"]["shared_bytes"] >= reports["tracker"]["bytes"]  # the weights' pages: shared
