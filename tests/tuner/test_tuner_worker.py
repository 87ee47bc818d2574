"""The tuner's bus node: keyframes from messages or the shared keyframe buffer, prompt versions out."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from ipc.config import ConfigError, from_plain
from ipc.keyframe_buffer import KeyframeBuffer, default_layout
from ipc.keyframe_reader import KeyframeUnavailable
from ipc.schema import Control, KeyframeAdded, KeyframeUpdated, PromptVersion, TuningStats, decode, encode
from model.errors import PromptError
from model.run_config import ModelConfig
from tests.tuner.tuner_toynet import ToyNet
from tuner.config import TuningConfig
from tuner.swap import PromptVersion as Version
from tuner.swap import TrackerPrompt
from tuner.tuner import PromptTuner
from tuner.worker import TunerNode, rgb_to_input

H = W = 32


def _rgb(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _kf(kf_id: int, *, with_arrays: bool = True) -> KeyframeAdded:
    pts = np.ones((H, W, 3), np.float32) * (1 + kf_id)
    return KeyframeAdded(kf_id=kf_id, frame_index=3 * kf_id, timestamp=0.1 * kf_id, T_world_cam=np.eye(1, 8)[0],
                         rgb=_rgb(kf_id) if with_arrays else None, pointmap=pts if with_arrays else None,
                         conf=np.full((H, W), 2.0, np.float32) if with_arrays else None)


def _node(**cfg: object) -> TunerNode:
    config = TuningConfig(**{"n_tokens": 4, "iters_per_keyframe": 2, "lr": 1e-2, **cfg})  # type: ignore[arg-type]
    return TunerNode(PromptTuner(ToyNet(), config=config))


def test_messages_in_prompt_versions_out_and_the_tracker_swaps_them() -> None:
    node = _node()
    tracker = TrackerPrompt(node.tuner.latest)
    published: list[PromptVersion] = []
    for k in range(4):
        assert node.handle(_kf(k)) == []
        out = node.step()
        assert isinstance(out[-1], TuningStats)
        for m in out:
            m2 = decode(encode(m))  # what the bus delivers
            if isinstance(m2, PromptVersion):
                published.append(m2)
                v = Version(version=m2.version, prompt=torch.from_numpy(np.array(m2.prompt)))
                assert tracker.offer(v)
                assert tracker.swap() is v
    assert [m.version for m in published] == [1, 2, 3]  # keyframe 0 trains nothing
    assert published[-1].kf_ids == [2, 3]
    assert torch.equal(tracker.current.prompt, node.tuner.latest.prompt)
    s = node.summary()
    assert s["version"] == 3 and s["published"] == 3 and len(s["per_keyframe"]) == 4
    assert node.step() == []


def test_control_switches_tuning_off_and_on() -> None:
    node = _node()
    node.handle(_kf(0))
    node.handle(_kf(1))
    node.handle(Control(tuning=False))
    assert node.step() == []
    node.handle(Control(tuning=True))
    out = node.step()
    assert any(isinstance(m, PromptVersion) for m in out)


def test_pointmaps_come_from_the_keyframe_buffer(tmp_path: Path) -> None:
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W), chunk_slots=4)
    try:
        for k in range(2):
            buf.append(rgb=_rgb(k), pointmap=np.ones((H, W, 3), np.float32), conf=np.ones((H, W), np.float32),
                       n_fused=np.int64(1), frame_index=np.int64(k), timestamp=np.float64(k),
                       intrinsics=np.zeros(4), T_world_cam=np.eye(1, 8)[0])
        node = TunerNode(PromptTuner(ToyNet(), config=TuningConfig(n_tokens=4, iters_per_keyframe=1)),
                         keyframe_dir=str(tmp_path))
        node.handle(_kf(0, with_arrays=False))
        # the tracker keeps fusing keyframe 0 after the message; the tuner must train on the fused state
        buf.write(0, pointmap=np.full((H, W, 3), 7.0, np.float32), conf=np.full((H, W), 5.0, np.float32),
                  n_fused=np.int64(4))
        node.handle(_kf(1, with_arrays=True))  # arrays in a message are ignored: the buffer is the one copy
        kf0 = node.tuner.keyframe(0)  # read now, from the buffer
        assert float(kf0.pts.mean()) == 7.0 and float(kf0.conf.mean()) == 5.0
        assert torch.equal(node.tuner.keyframe(1).image, rgb_to_input(_rgb(1)))
        assert float(node.tuner.keyframe(1).pts.mean()) == 1.0
        assert node.tuner.stored_keyframes == 0 and node.tuner.keyframe_ids == [0, 1]
        out = node.step() + node.step()  # keyframe 1 against keyframe 0's fused map, then keyframe 0 (nothing)
        assert any(isinstance(m, PromptVersion) for m in out)
        node.close()
    finally:
        buf.close()


def test_keyframe_updated_replaces_the_fused_pointmap() -> None:
    node = _node()
    node.handle(_kf(0))
    node.handle(KeyframeUpdated(kf_id=0, n_fused=3, pointmap=np.full((H, W, 3), 4.0, np.float32),
                                conf=np.full((H, W), 9.0, np.float32)))
    assert float(node.tuner.keyframe(0).pts.mean()) == 4.0


def test_bad_inputs() -> None:
    node = _node()
    with pytest.raises(KeyframeUnavailable, match="keyframe 0: the message carries no .'rgb'. and this process has "
                       "no shared buffer"):
        node.handle(_kf(0, with_arrays=False))
    with pytest.raises(ValueError, match="uint8"):
        rgb_to_input(np.zeros((H, W, 3), np.float32))
    cfg = from_plain(TuningConfig, {"mode": "local", "iters_per_keyframe": 8, "betas": [0.8, 0.9]}, path="tuning")
    assert cfg.mode == "local" and cfg.iters_per_keyframe == 8 and cfg.betas == (0.8, 0.9)
    with pytest.raises(ConfigError, match="unknown config key 'tuning.unknown'"):  # refused, as everywhere
        from_plain(TuningConfig, {"unknown": 1}, path="tuning")
    with pytest.raises(ConfigError, match="'tuning.mode' must be 'auto' or"):
        from_plain(TuningConfig, {"mode": "sometimes"}, path="tuning")
    with pytest.raises(ConfigError, match="tuning.lam: lam must lie in"):
        from_plain(TuningConfig, {"lam": 2.0}, path="tuning")


def test_build_tuner_from_a_run_config(shared_dir: Path, tmp_path: Path) -> None:
    from tuner.prompt_io import save_prompt
    from tuner.worker import build_tuner

    ckpt = shared_dir / "fixtures" / "mast3r_tiny" / "checkpoint.pth"
    m = ModelConfig(checkpoint=str(ckpt), device="cpu")
    tuning = TuningConfig(mode="local", n_tokens=8)
    tuner = build_tuner(model_config=m, tuning=tuning)
    assert tuner.config.mode == "local" and tuple(tuner.latest.prompt.shape) == (4, 8, 64)
    saved = save_prompt(tmp_path / "prompt.safetensors", Version.snapshot(torch.full((4, 8, 64), 0.5), version=7))
    again = build_tuner(model_config=dataclasses.replace(m, prompt=str(saved)), tuning=tuning)
    assert again.version == 7 and float(again.latest.prompt.mean()) == 0.5
    wrong = save_prompt(tmp_path / "wrong.safetensors", Version.snapshot(torch.zeros(4, 32, 64), version=1))
    with pytest.raises(PromptError, match="another model"):
        build_tuner(model_config=dataclasses.replace(m, prompt=str(wrong)), tuning=tuning)


def test_out_of_order_keyframes_are_ignored_not_fatal(caplog: pytest.LogCaptureFixture) -> None:
    node = _node()
    node.handle(_kf(0))
    node.handle(_kf(2))
    with caplog.at_level("WARNING", logger="online3r.tuner"):
        assert node.handle(_kf(1)) == []
    assert node.tuner.keyframe_ids == [0, 2] and "ignored" in caplog.text
    again = KeyframeAdded(kf_id=2, frame_index=6, timestamp=0.2, T_world_cam=np.eye(1, 8)[0], rgb=_rgb(7))
    node.handle(again)  # re-sent without a pointmap: keeps the one it had
    assert node.tuner.keyframe(2).pts is not None and node.tuner.backlog == 2
