"""The tracker node (frontend/worker.py): keyframe buffer ownership, messages per frame, prompts, poses, reloc;
and one short run of the real frontend tracker with the oracle predictor through the adapter."""

from __future__ import annotations

import numpy as np
import pytest

from frontend.worker import FusedKeyframe, NewKeyframe, RelocKeyframe, TrackerNode, TrackResult
from ipc.keyframe_buffer import KeyframeBuffer
from ipc.schema import (
    EndOfStream,
    FrameMsg,
    KeyframeAdded,
    KeyframeUpdated,
    PosesUpdated,
    PromptVersion,
    RelocRequest,
    RelocResult,
    TrackingState,
)

H, W = 8, 10
I8 = np.array([0, 0, 0, 0, 0, 0, 1, 1.0])


def _kf(x):
    return NewKeyframe(rgb=np.full((H, W, 3), x, np.uint8), pointmap=np.full((H, W, 3), x, np.float32),
                       conf=np.full((H, W), 2.0, np.float32), T_world_cam=I8 + [x, 0, 0, 0, 0, 0, 0, 0])


class Scripted:
    """Frame 0: keyframe; 1: tracked + fused; 2: lost; reloc of frame 2 makes it keyframe 1."""

    def __init__(self):
        self.poses, self.prompt, self.calls = None, None, 0

    def process(self, frame):
        i = frame.index
        if i == 0:
            return TrackResult("init", I8, 0, I8, new_keyframe=_kf(0))
        if i == 1:
            return TrackResult("tracking", I8, 0, I8, fused=FusedKeyframe(0, np.ones((H, W, 3), np.float32),
                                                                          np.full((H, W), 3.0, np.float32), 2))
        return TrackResult("lost", I8, -1, I8)

    def set_keyframe_poses(self, ids, poses):
        self.poses = (ids.tolist(), poses.copy())

    def set_prompt(self, prompt, version):
        self.prompt = version

    def relocalised(self, *, index, kf_id, T_world_cam):
        return RelocKeyframe(_kf(5), kf_id=1, index=index, timestamp=0.2)


def _frame(i):
    return FrameMsg(index=i, source_index=i, timestamp=0.1 * i, rgb=np.zeros((H, W, 3), np.uint8))


def test_tracker_node_protocol(tmp_path):
    t = Scripted()
    node = TrackerNode(t, keyframe_dir=str(tmp_path), initial_prompt=(np.zeros((1, 2, 3), np.float32), 0))
    out0 = node.handle_frame(_frame(0))
    assert [type(m) for m in out0] == [PromptVersion, KeyframeAdded, TrackingState]
    assert out0[1].kf_id == 0 and out0[1].pointmap.shape == (H, W, 3) and out0[2].is_keyframe
    out1 = node.handle_frame(_frame(1))
    assert [type(m) for m in out1] == [KeyframeUpdated, TrackingState] and out1[0].n_fused == 2
    reader = KeyframeBuffer.attach(tmp_path, role="backend")
    assert len(reader) == 1 and float(reader.read(0, "conf")["conf"][0, 0]) == 3.0
    out2 = node.handle_frame(_frame(2))
    assert [type(m) for m in out2] == [RelocRequest, TrackingState] and out2[1].state == "lost"
    got = node.handle(RelocResult(index=2, success=True, kf_id=0, T_world_cam=I8))
    assert len(got) == 1 and isinstance(got[0], KeyframeAdded) and got[0].kf_id == 1 and len(reader) == 2
    node.handle(PosesUpdated(version=1, kf_ids=np.array([0, 1]), T_world_cam=np.tile(I8, (2, 1))))
    assert t.poses[0] == [0, 1]
    node.handle(PromptVersion(version=4, prompt=np.ones((1, 2, 3), np.float32)))
    node.handle(PromptVersion(version=2, prompt=np.ones((1, 2, 3), np.float32)))  # older: refused
    assert t.prompt is None and node.prompt_version == 0  # offered; swapped in only before the next frame
    out3 = node.handle_frame(_frame(3))
    assert t.prompt == 4 and node.prompt_version == 4 and out3[-1].prompt_version == 4
    assert out3[-1].rgb.shape == (H, W, 3) and out3[-1].rgb.dtype == np.uint8  # thumbnail for the viewer
    assert node.handle_frame(EndOfStream(n_frames=4))[0].n_frames == 4
    s = node.summary()
    assert s["frames"] == 4 and s["keyframes"] == 2 and s["lost_frames"] == 2 and s["relocalised"] == 1
    assert s["prompts_refused"] == 1 and s["prompt_version"] == 4
    reader.close()
    node.close()


@pytest.mark.slow
def test_real_frontend_tracker_with_oracle(tmp_path, kitchen, capfd):
    """Three frames of the 7-Scenes excerpt through the frontend's Tracker (oracle predictor), single-process."""
    from tests.app.helpers import run_app, summary, tum_lines, write_config

    out = tmp_path / "out"
    cfg = write_config(tmp_path / "c.yaml", modules={})  # the real modules, 224 px
    code = run_app(["--dataset", str(kitchen), "--max-frames", "3", "--predictor", "oracle", "--no-viewer",
                    "--single-process", "--out", str(out), "--tuning", "off", "--config", str(cfg)])
    assert code == 0, capfd.readouterr().err
    s = summary(out)
    assert s["frames"] == 3 and s["keyframes"] >= 1 and s["lost_frames"] == 0
    assert s["ate_rmse"] < 0.01  # oracle depth noise only; the frontend issue's bound is looser
    assert len(tum_lines(out / "trajectory.txt")) == 3 and s["map_points"] > 1000
    assert {"network", "track"} <= set(s["stage_seconds"])


def test_keyframe_added_carries_oracle_inputs_when_the_frame_has_them(tmp_path):
    node = TrackerNode(Scripted(), keyframe_dir=str(tmp_path))
    f = FrameMsg(index=0, source_index=0, timestamp=0.0, rgb=np.zeros((H, W, 3), np.uint8),
                 depth=np.ones((H, W), np.float32), T_world_cam_gt=np.eye(4))
    kf = [m for m in node.handle_frame(f) if isinstance(m, KeyframeAdded)][0]
    assert kf.depth.shape == (H, W) and kf.T_world_cam_gt.shape == (4, 4)
    node.close()


class _PromptSpy(Scripted):
    """Records the prompt version in use while each frame is processed."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def process(self, frame):
        self.seen.append(self.prompt)
        return TrackResult("tracking", I8, 0, I8)


def test_tracker_node_validates_prompts_and_swaps_between_frames(tmp_path):
    t = _PromptSpy()
    node = TrackerNode(t, keyframe_dir=str(tmp_path), initial_prompt=(np.zeros((2, 3, 4), np.float32), 0))
    node.handle_frame(_frame(0))
    bad = np.ones((2, 3, 4), np.float32)
    bad[0, 0, 0] = np.nan
    node.handle(PromptVersion(version=1, prompt=bad))  # non-finite: refused
    node.handle(PromptVersion(version=2, prompt=np.ones((2, 5, 4), np.float32)))  # another shape: refused
    node.handle_frame(_frame(1))
    assert t.seen == [None, None] and node.prompts_refused == 2
    node.handle(PromptVersion(version=3, prompt=np.full((2, 3, 4), 0.5, np.float32)))
    node.handle(PromptVersion(version=5, prompt=np.full((2, 3, 4), 0.7, np.float32)))  # newest offered wins
    node.handle_frame(_frame(2))
    assert t.seen[-1] == 5 and node.prompt_version == 5 and node.prompt_state.swaps == 1
    node.close()


def test_tracker_node_without_initial_prompt_takes_the_first_valid_version(tmp_path):
    t = _PromptSpy()
    node = TrackerNode(t, keyframe_dir=str(tmp_path))  # e.g. an oracle run: no prompt of its own
    node.handle(PromptVersion(version=1, prompt=np.ones((2, 3), np.float32)))  # not [L, N, D]: refused
    node.handle(PromptVersion(version=1, prompt=np.ones((1, 2, 3), np.float32)))
    node.handle_frame(_frame(0))
    assert t.seen == [1] and node.prompts_refused == 1
    node.close()


def test_thumbnail_bounds_the_long_side():
    from frontend.worker import THUMBNAIL_MAX_SIDE, thumbnail

    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    th = thumbnail(img)
    assert th.shape == (120, THUMBNAIL_MAX_SIDE, 3) and th.dtype == np.uint8
    small = np.zeros((20, 30, 3), np.uint8)
    assert thumbnail(small).shape == (20, 30, 3)
