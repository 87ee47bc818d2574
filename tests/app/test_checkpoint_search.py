"""Checkpoint discovery (app/checkpoints.py): ``--checkpoint`` wins, then ``$ONLINE3R_CHECKPOINT``, then the official
file in ./checkpoints/ and ~/.cache/online3r/; found nothing, a run on the user's own input says in its first line
that the bundled network is a synthetic-room demo network, names the official checkpoint and where to get it, and
runs that network at its own size; summary.json records the choice."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app import checkpoints, demo
from app.config import config_from_dict
from app.lifecycle import BadInput
from app.run import resolve
from frontend.ingest import plan_resize
from tests.app.helpers import run_app, summary


@pytest.fixture
def nowhere(tmp_path, monkeypatch):
    """No checkpoint anywhere: the variable unset, an empty current folder and an empty home."""
    if demo.demo_checkpoint() is None:
        pytest.skip("the bundled demo network is not installed")
    monkeypatch.delenv(checkpoints.ENV_VAR, raising=False)
    home, cwd = tmp_path / "home", tmp_path / "cwd"
    home.mkdir()
    cwd.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(cwd)
    return tmp_path


def _fake_official(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"PK\x03\x04" + bytes(60))  # a zip header: passes the quick check (the loader reads it later)
    return path


def _video(path: Path, n: int = 6) -> Path:
    """A small mp4 (mp4v) of textured 320x240 frames, a slow pan."""
    rng = np.random.default_rng(0)
    world = cv2.GaussianBlur(rng.integers(0, 255, (240, 420, 3), dtype=np.uint8), (5, 5), 0)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (320, 240))
    assert w.isOpened()
    for i in range(n):
        w.write(np.ascontiguousarray(world[:, 8 * i:8 * i + 320]))
    w.release()
    return path


def _video_cfg(video: Path, **model):
    return config_from_dict({"source": {"video": str(video)}, "model": model, "tuning": {"mode": "off"}})


def test_search_order(nowhere, monkeypatch):
    assert checkpoints.find_checkpoint() is None
    cached = _fake_official(nowhere / "home" / ".cache" / "online3r" / checkpoints.OFFICIAL_NAME)
    got = checkpoints.find_checkpoint()
    assert got.path == str(cached.resolve()) and got.found == "~/.cache/online3r/" and got.kind == "official"
    local = _fake_official(nowhere / "cwd" / "checkpoints" / checkpoints.OFFICIAL_NAME)
    got = checkpoints.find_checkpoint()
    assert got.path == str(local.resolve()) and got.found == "./checkpoints/"
    mine = _fake_official(nowhere / "mine.pth")
    monkeypatch.setenv(checkpoints.ENV_VAR, str(mine))
    got = checkpoints.find_checkpoint()
    assert got.path == str(mine.resolve()) and got.found == "$ONLINE3R_CHECKPOINT"
    monkeypatch.setenv(checkpoints.ENV_VAR, str(nowhere / "absent.pth"))
    with pytest.raises(BadInput, match="ONLINE3R_CHECKPOINT=.*absent.pth does not name a checkpoint file"):
        checkpoints.find_checkpoint()


def test_env_var_is_used_and_said_first_and_an_explicit_checkpoint_wins(nowhere, monkeypatch):
    video = _video(nowhere / "v.mp4", n=2)
    mine = _fake_official(nowhere / "mine.pth")
    monkeypatch.setenv(checkpoints.ENV_VAR, str(mine))
    cfg = _video_cfg(video)
    r = resolve(cfg)
    assert cfg.model.checkpoint == str(mine.resolve()) and cfg.model.image_size == 512
    assert r.checkpoint.found == "$ONLINE3R_CHECKPOINT" and r.checkpoint.kind == "official"
    assert r.notes[0] == f"network: MASt3R checkpoint {mine.resolve()} ($ONLINE3R_CHECKPOINT)"
    other = _fake_official(nowhere / "other.pth")
    cfg = _video_cfg(video, checkpoint=str(other))
    r = resolve(cfg)
    assert cfg.model.checkpoint == str(other.resolve()) and r.checkpoint.found == "--checkpoint"
    assert "($ONLINE3R_CHECKPOINT)" not in " ".join(r.notes)


def test_nothing_found_warns_first_and_keeps_the_demo_network_at_its_size(nowhere):
    video = _video(nowhere / "v.mp4", n=2)
    cfg = _video_cfg(video)
    r = resolve(cfg)
    assert r.checkpoint.kind == "demo" and r.checkpoint.found == "bundled"
    first = r.notes[0]
    assert "DEMO network" in first and "synthetic rooms at 128x96" in first and "will not reconstruct" in first
    assert checkpoints.OFFICIAL_NAME in first and checkpoints.OFFICIAL_URL in r.notes[1]
    assert cfg.model.image_size == 128 == max(checkpoints.demo_input_size())  # never 512
    plan = plan_resize(640, 480, size=128)  # a long side, like 512
    assert plan.resized == (128, 96) and plan.crop == (0, 0, 128, 96)
    cfg = _video_cfg(video, image_size=512)  # asked for: honoured, with a warning
    r = resolve(cfg)
    assert cfg.model.image_size == 512
    assert any("trained at 128x96; --image-size 512" in n for n in r.notes)
    # the demo itself stays the demo: no warning, its own size
    cfg = config_from_dict({"source": {"demo": True}})
    r = resolve(cfg)
    assert not any(checkpoints.OFFICIAL_NAME in n for n in r.notes) and cfg.model.image_size == 0


@pytest.mark.slow
def test_video_run_first_line_and_summary(nowhere, capfd):
    """A short --video run on the network predictor with nothing found: what the user reads first, the network's
    input size (the keyframe images are the network's input) and summary.json's record."""
    video = _video(nowhere / "v.mp4")
    out = nowhere / "out"
    code = run_app(["--video", str(video), "--single-process", "--no-viewer", "--tuning", "off", "--out", str(out)])
    cap = capfd.readouterr()
    assert code == 0, cap.err
    first = cap.err.splitlines()[0]
    assert first.startswith("online3r: WARNING: no MASt3R checkpoint found") and checkpoints.OFFICIAL_NAME in first
    s = summary(out)
    assert s["checkpoint"] == {"path": str(demo.DEMO_CHECKPOINT.resolve()), "kind": "demo", "found": "bundled"}
    assert s["frames"] == 6 and s["config"]["model"]["image_size"] == 128
    png = sorted((out / "keyframes").glob("*.png"))[0]
    assert cv2.imread(str(png)).shape[:2] == (96, 128)  # 320x240 -> 128x96, not 512x384
    assert cap.out.splitlines()[-1] == f"online3r: to look at this run again: online3r-view {out}"
