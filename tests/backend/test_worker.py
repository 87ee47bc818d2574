"""The backend node: messages in, PosesUpdated / RelocResult out (no sockets: the Node protocol directly)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from backend.config import BackendConfig
from backend.errors import BackendError
from backend.worker import BackendNode, make_node
from frontend.config import FrontendConfig, MatchingConfig
from frontend.keyframes import KeyframeStore
from frontend.predictor import OracleConfig, OraclePredictor
from frontend.synthetic import default_intrinsics
from frontend.tracker import Tracker
from ipc.schema import KeyframeAdded, KeyframeUpdated, PosesUpdated, RelocRequest, RelocResult
from ipc.worker_link import Node
from model.run_config import ModelConfig
from tests.backend.scenario import OracleTokens, circle_poses, make_frames
from tuner.config import TuningConfig


class _ByFrameId:
    """The oracle, fed with the full test frames (depth, ground truth) looked up by frame id."""

    def __init__(self, pred, frames):
        self.pred, self.frames = pred, {f.frame_id: f for f in frames}

    def mono(self, view):
        return self.pred.mono(self.frames[view.frame_id])

    def pair(self, v1, v2):
        return self.pred.pair(self.frames[v1.frame_id], self.frames[v2.frame_id])


class _TokensByFrameId:
    def __init__(self, inner, frames):
        self.inner, self.frames = inner, frames

    def tokens(self, view):
        return self.inner.tokens(self.frames[view.frame_id])


def _tracked(n_frames: int | None = None):
    """Frames of the test circle (the first ``n_frames``), their intrinsics, the oracle and the tracker's
    keyframes after tracking them."""
    frames = make_frames(circle_poses(48, turns=0.8))[:n_frames]
    K = default_intrinsics(48, 36)
    oracle = OraclePredictor(K, config=OracleConfig(depth_noise=0.01))
    store = KeyframeStore()
    tr = Tracker(oracle, keyframes=store, intrinsics=K)
    for f in frames:
        tr.step(f)
    return frames, K, oracle, store


def _added(kf, kf_id):
    H, W = kf.shape
    return KeyframeAdded(kf_id=kf_id, frame_index=kf.frame_id, timestamp=kf.timestamp, T_world_cam=kf.T_WC.numpy(),
                         rgb=kf.rgb.numpy(), pointmap=kf.X.reshape(H, W, 3).numpy(),
                         conf=kf.average_conf().reshape(H, W).numpy())


def test_node_optimises_keyframes_and_relocalises():
    frames, K, oracle, store = _tracked(20)
    assert len(store) >= 3
    by_id = _ByFrameId(oracle, frames)
    node = BackendNode(make_predictor=lambda _K: by_id,
                       tokens=lambda _p: _TokensByFrameId(OracleTokens(K), by_id.frames))
    assert isinstance(node, Node)
    out = []
    for i in range(len(store)):
        assert node.handle(_added(store[i], i)) == []
        node.handle(KeyframeUpdated(kf_id=i, n_fused=1, pointmap=store[i].X.reshape(36, 48, 3).numpy(),
                                    conf=store[i].average_conf().reshape(36, 48).numpy()))
        out += node.step()
    assert node.step() == []
    msgs = [m for m in out if isinstance(m, PosesUpdated)]
    assert [m.version for m in msgs] == list(range(1, len(store)))  # keyframe 0 alone: nothing solved
    last = msgs[-1]
    assert last.kf_ids.tolist() == list(range(len(store)))
    assert np.array_equal(last.T_world_cam[0], store[0].T_WC.numpy())
    assert last.edges.shape[1] == 2 and len(last.edges) >= len(store) - 1
    # A lost frame near the map relocalises; a black one does not.
    black = make_frames(circle_poses(48, turns=0.8), cut=range(48))[19]
    node.handle(RelocRequest(index=100, timestamp=100.0, rgb=black.rgb.numpy()))
    by_id.frames[100] = black
    (res,) = node.step()
    assert isinstance(res, RelocResult) and not res.success
    by_id.frames[101] = frames[19]
    node.handle(RelocRequest(index=101, timestamp=101.0, rgb=frames[19].rgb.numpy()))
    (res,) = node.step()
    assert isinstance(res, RelocResult) and res.success and res.kf_id >= 0 and res.T_world_cam.shape == (8,)
    # The tracker turns the frame into a keyframe: it is joined to the verified candidates only.
    n = len(node.store)
    kf = store[len(store) - 1]
    msg = KeyframeAdded(kf_id=n, frame_index=101, timestamp=101.0, T_world_cam=res.T_world_cam, rgb=kf.rgb.numpy(),
                        pointmap=kf.X.reshape(36, 48, 3).numpy(), conf=kf.average_conf().reshape(36, 48).numpy())
    node.handle(msg)
    (pu,) = node.step()
    assert isinstance(pu, PosesUpdated) and pu.kf_ids.tolist() == list(range(n + 1))
    new_edges = [tuple(e) for e in pu.edges.tolist() if n in e]
    assert (res.kf_id, n) in new_edges or (n, res.kf_id) in new_edges
    assert (n - 1, n) not in new_edges or res.kf_id == n - 1  # no automatic consecutive edge
    s = node.summary()
    assert s["relocalisations"] == 1 and s["reloc_failures"] == 1
    node.close()


def test_a_node_behind_the_tracker_joins_queued_keyframes_before_one_solve():
    """max_batch: keyframes that queued while the backend worked join the graph together and are solved once; the
    graph is the one-at-a-time node's (same edges), its poses come from fewer solves."""
    frames, K, oracle, store = _tracked()
    n = len(store)
    assert n >= 5
    by_id = _ByFrameId(oracle, frames)

    def node_with(max_batch):
        return BackendNode(make_predictor=lambda _K: by_id, config=BackendConfig(max_batch=max_batch),
                           tokens=lambda _p: _TokensByFrameId(OracleTokens(K), by_id.frames))

    one, batched = node_with(1), node_with(3)
    out_one, out_b = [], []
    for i in range(n):  # one-at-a-time: a step after every keyframe
        one.handle(_added(store[i], i))
        out_one += one.step()
    for i in range(n):  # batched: every keyframe arrives before the backend gets to work
        batched.handle(_added(store[i], i))
    while (msgs := batched.step()):
        out_b += msgs
    assert len(out_one) == n - 1  # keyframe 0 alone: nothing solved
    assert len(out_b) == -(-n // 3)  # batches [0, 1, 2], [3, 4, 5], ...: one solve each
    assert batched.summary()["keyframes_batched"] == n - -(-n // 3)
    assert one.summary()["keyframes_batched"] == 0
    edges = lambda m: sorted(map(tuple, m.edges.tolist()))  # noqa: E731
    assert edges(out_b[-1]) == edges(out_one[-1]) and out_b[-1].kf_ids.tolist() == list(range(n))
    assert batched.backend.n_solves == len(out_b) < one.backend.n_solves
    gap = np.abs(out_b[-1].T_world_cam[:, :3] - out_one[-1].T_world_cam[:, :3]).max()  # positions, path ~3 units
    assert gap < 1e-2  # the same graph solved to the same poses (measured 3e-4)
    one.close()
    batched.close()
    with pytest.raises(BackendError, match="max_batch"):
        BackendConfig(max_batch=0)


def test_node_without_predictor_keeps_tracked_poses():
    from ipc.transport import Endpoints
    from ipc.worker_link import WorkerSpec

    spec = WorkerSpec(role="backend", run_id="t", endpoints=Endpoints("inproc://a", "inproc://b", "inproc://c"),
                      config=SimpleNamespace(model=ModelConfig(predictor="oracle", device="cpu"),
                                             backend=BackendConfig(), tuning=TuningConfig(),
                                             frontend=FrontendConfig(matching=MatchingConfig(radius=1))))
    node = make_node(spec)
    assert node.info["config"]["backend"]["solver"]["max_pixels_per_edge"] == 1024  # the CPU cap
    assert node.matching.radius == 1 and node.info["config"]["matching"]["radius"] == 1  # the run's matcher
    rgb = np.zeros((32, 48, 3), np.uint8)
    msg = KeyframeAdded(kf_id=0, frame_index=0, timestamp=0.0, T_world_cam=np.array([0, 0, 0, 0, 0, 0, 1, 1.0]),
                        rgb=rgb, pointmap=np.ones((32, 48, 3), np.float32), conf=np.ones((32, 48), np.float32),
                        intrinsics=[40.0, 40.0, 23.5, 15.5])
    assert node.handle(msg) == [] and node.step() == []
    assert "depth and ground truth" in node.summary()["disabled"]
    (res,) = (node.handle(RelocRequest(index=3, timestamp=0.1, rgb=rgb)) or node.step())
    assert isinstance(res, RelocResult) and not res.success
    assert torch.is_tensor(node.store.poses())


def test_node_reads_maps_from_and_writes_poses_to_the_shared_buffer(tmp_path):
    from ipc.keyframe_buffer import KeyframeBuffer, default_layout

    frames, K, oracle, store = _tracked(16)
    (tmp_path / "kf").mkdir(mode=0o700)
    buf = KeyframeBuffer.create(tmp_path / "kf", fields=default_layout(height=36, width=48))
    by_id = _ByFrameId(oracle, frames)
    node = BackendNode(make_predictor=lambda _K: by_id, keyframe_dir=str(tmp_path / "kf"),
                       tokens=lambda _p: _TokensByFrameId(OracleTokens(K), by_id.frames))
    out = []
    for i in range(len(store)):
        kf = store[i]
        buf.append(rgb=kf.rgb.numpy(), pointmap=kf.X.reshape(36, 48, 3).numpy() * 2.0,
                   conf=kf.average_conf().reshape(36, 48).numpy(), n_fused=1, frame_index=kf.frame_id,
                   timestamp=kf.timestamp, intrinsics=np.full(4, np.nan), T_world_cam=kf.T_WC.numpy())
        node.handle(KeyframeAdded(kf_id=i, frame_index=kf.frame_id, timestamp=kf.timestamp,
                                  T_world_cam=kf.T_WC.numpy()))
        # The tracker fused a new map into the buffer (here: the true scale back); the message has no arrays.
        buf.write(i, pointmap=kf.X.reshape(36, 48, 3).numpy())
        node.handle(KeyframeUpdated(kf_id=i, n_fused=2))
        out += node.step()
    assert torch.allclose(node.store[0].X, store[0].X)  # the update was read before solving
    last = [m for m in out if isinstance(m, PosesUpdated)][-1]
    np.testing.assert_allclose(buf.poses(), last.T_world_cam)
    node.close()
    buf.close()
