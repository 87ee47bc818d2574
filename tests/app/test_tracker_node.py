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
    assert out0[1].kf_id == 0 and out0[2].is_keyframe
    assert out0[1].rgb is None and out0[1].pointmap is None and out0[1].conf is None  # the buffer holds them
    out1 = node.handle_frame(_frame(1))
    assert [type(m) for m in out1] == [KeyframeUpdated, TrackingState] and out1[0].n_fused == 2
    reader = KeyframeBuffer.attach(tmp_path, role="backend")
    assert len(reader) == 1 and float(reader.read(0, "conf")["conf"][0, 0]) == 3.0
    assert reader.read(0, "pointmap")["pointmap"].shape == (H, W, 3)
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


class _WithDepth(Scripted):
    """A keyframe with sensor depth, as the frontend reports one in oracle runs."""

    def process(self, frame):
        res = super().process(frame)
        if res.new_keyframe is not None:
            res.new_keyframe.depth = np.full((H, W), 2.0, np.float32)
        return res


def test_oracle_inputs_go_to_the_buffer_and_the_ground_truth_pose_in_the_message(tmp_path):
    node = TrackerNode(_WithDepth(), keyframe_dir=str(tmp_path))
    f = FrameMsg(index=0, source_index=0, timestamp=0.0, rgb=np.zeros((H, W, 3), np.uint8),
                 depth=np.ones((H, W), np.float32), T_world_cam_gt=np.eye(4))
    kf = [m for m in node.handle_frame(f) if isinstance(m, KeyframeAdded)][0]
    assert kf.depth is None and kf.T_world_cam_gt.shape == (4, 4)
    buf = KeyframeBuffer.attach(tmp_path, role="backend")
    assert float(buf.read(0, "depth")["depth"].mean()) == 2.0
    buf.close()
    node.close()


def test_keyframe_messages_carry_arrays_only_for_remote_workers(tmp_path):
    node = TrackerNode(_WithDepth(), keyframe_dir=str(tmp_path / "a"), send_keyframe_arrays=True)
    (tmp_path / "a").mkdir()
    kf = [m for m in node.handle_frame(_frame(0)) if isinstance(m, KeyframeAdded)][0]
    assert kf.rgb.shape == (H, W, 3) and kf.pointmap.shape == (H, W, 3) and kf.conf.shape == (H, W)
    assert float(kf.depth.mean()) == 2.0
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


class _Sharing(Scripted):
    """Records the keyframes the node hands back as shared-buffer views."""

    def __init__(self):
        super().__init__()
        self.shared = {}

    def share_keyframe(self, kf_id, arrays):
        self.shared[kf_id] = arrays


def test_final_keyframes_are_handed_back_as_buffer_views(tmp_path):
    t = _Sharing()
    node = TrackerNode(t, keyframe_dir=str(tmp_path))
    node.handle_frame(_frame(0))
    node.handle_frame(_frame(1))
    assert t.shared == {}  # keyframe 0 is current: the frontend keeps fusing into its own copy
    node.handle_frame(_frame(2))  # lost; the relocalised frame becomes keyframe 1
    node.handle(RelocResult(index=2, success=True, kf_id=0, T_world_cam=I8))
    assert set(t.shared) == {0} and node.summary()["keyframes_shared"] == 1
    views = t.shared[0]
    assert set(views) == {"rgb", "pointmap", "conf"}
    node.buffer.write(0, pointmap=np.full((H, W, 3), 6.0, np.float32))
    assert float(views["pointmap"].mean()) == 6.0  # views of the slot, not copies
    node.close()


def test_the_frontend_reads_a_shared_keyframe_from_the_buffer(tmp_path):
    import torch

    from frontend.config import FrontendConfig
    from frontend.fusion import init_map
    from frontend.keyframes import Frame, Keyframe, KeyframeStore
    from frontend.worker import FrontendFrameTracker
    from ipc.keyframe_buffer import default_layout
    from model.run_config import ModelConfig

    fft = FrontendFrameTracker(model=ModelConfig(predictor="oracle"), frontend=FrontendConfig())
    store = KeyframeStore()
    rgb = torch.full((H, W, 3), 9, dtype=torch.uint8)
    state = init_map(torch.full((H * W, 3), 2.0), torch.full((H * W,), 3.0))
    state.N = 2  # two fused maps: average confidence 1.5
    kf = Keyframe.from_frame(Frame(frame_id=0, timestamp=0.0, rgb=rgb), T_WC=torch.tensor(I8), state=state)
    store.append(kf)
    fft.tracker = type("T", (), {"keyframes": store})()
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W))
    buf.append(rgb=rgb.numpy(), pointmap=kf.X.reshape(H, W, 3).numpy(),
               conf=kf.average_conf().reshape(H, W).numpy(), n_fused=2, frame_index=0, timestamp=0.0,
               intrinsics=np.zeros(4), T_world_cam=I8)
    before = kf.average_conf().clone()
    fft.share_keyframe(0, {n: buf.view(0, n) for n in ("rgb", "pointmap", "conf")})
    assert kf.img is None and kf.N == 1 and torch.equal(kf.average_conf(), before)
    assert np.shares_memory(kf.X.numpy(), buf.view(0, "pointmap")) and torch.equal(kf.rgb, rgb)
    buf.close()


def test_the_frontend_compiles_its_kernels_before_the_first_frame_and_reports_them(tmp_path):
    """The matcher's kernels are compiled when the tracker builds on the first frame (dynamo's cheap ``eager``
    backend here); the time is reported as ``setup_seconds`` with the kernels, not as a per-frame stage."""
    from frontend.config import FrontendConfig, MatchingConfig
    from frontend.worker import FrontendFrameTracker
    from model.run_config import ModelConfig

    h, w = 24, 32
    fe = FrontendConfig(matching=MatchingConfig(refine_compile="eager", match_compile="eager"))
    node = TrackerNode(FrontendFrameTracker(model=ModelConfig(predictor="oracle"), frontend=fe),
                       keyframe_dir=str(tmp_path))
    rng = np.random.default_rng(0)
    for i in range(2):
        f = FrameMsg(index=i, source_index=i, timestamp=0.1 * i, rgb=np.zeros((h, w, 3), np.uint8),
                     depth=(2.0 + 0.1 * rng.random((h, w))).astype(np.float32), T_world_cam_gt=np.eye(4),
                     intrinsics=[30.0, 30.0, w / 2 - 0.5, h / 2 - 0.5])
        out = node.handle_frame(f)
        assert any(isinstance(m, TrackingState) for m in out)
    s = node.summary()
    assert s["kernels"]["refine"] == "eager" and s["kernels"]["match"] == "eager"
    assert s["kernels"]["seconds"] > 0 and s["setup_seconds"] >= s["kernels"]["seconds"]
    st = s["stage_seconds"]
    assert "setup" not in st and s["frames"] == 2
    # the per-frame total is the frames' own work (network + track + the node's bookkeeping), not the set-up
    assert st["tracker_total"] - st["network"] - st["track"] < 0.25 * s["setup_seconds"] + 0.05, (st, s)
