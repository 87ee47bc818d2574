"""The backend follows the tuner's prompt versions: after a swap its edges decode as the tracker's network does."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import model
from backend.worker import BackendNode
from frontend.network import NetworkPredictor
from ipc.schema import EndOfStream, KeyframeAdded, Message, PromptVersion

H, W = 48, 64


class _Recording(NetworkPredictor):
    """The backend's network adapter, recording every pair it decodes (frame ids and predictions)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.pairs: list[tuple[int, int, int | None, tuple]] = []

    def pair(self, view1, view2):
        out = super().pair(view1, view2)
        self.pairs.append((int(view1.frame_id), int(view2.frame_id), self.prompt_version, out))
        return out


def _deliver(node: BackendNode, msg: Message) -> None:
    """As the bus does: only the message types the node subscribes to reach it."""
    if isinstance(msg, node.SUBSCRIBE):
        node.handle(msg)


def _keyframe(k: int) -> KeyframeAdded:
    g = np.random.default_rng(k)
    base = g.integers(0, 256, (H, W, 3))
    rgb = ((base + np.roll(base, 1, axis=1)) // 2).astype(np.uint8)
    identity = np.array([0, 0, 0, 0, 0, 0, 1, 1], np.float64)
    return KeyframeAdded(kf_id=k, frame_index=10 * k, timestamp=float(k), T_world_cam=identity, rgb=rgb,
                         pointmap=np.dstack([np.zeros((H, W, 2)), np.ones((H, W))]).astype(np.float32),
                         conf=np.full((H, W), 2.0, np.float32))


@pytest.fixture(scope="module")
def net(shared_dir):
    return model.load_checkpoint(shared_dir / "fixtures" / "mast3r_tiny" / "checkpoint.pth")


def test_after_a_swap_backend_edges_decode_as_the_tracker_does(net):
    torch.manual_seed(0)
    zero = net.new_prompt(4)
    rec = _Recording(net, prompt=zero, prompt_version=0)
    node = BackendNode(make_predictor=lambda _K: rec)
    for k in range(2):  # keyframe 1's edge to keyframe 0 is decoded with version 0 (features cached)
        _deliver(node, _keyframe(k))
        node.step()
    assert rec.pairs and {p[2] for p in rec.pairs} == {0}
    tuned = torch.randn_like(zero) * 0.5
    _deliver(node, PromptVersion(version=1, prompt=tuned.numpy(), kf_ids=[0, 1]))
    n_before = len(rec.pairs)
    _deliver(node, _keyframe(2))
    node.step()  # swaps between two solves, then decodes keyframe 2's edge to keyframe 1
    after = rec.pairs[n_before:]
    assert after and {p[2] for p in after} == {1}
    # the tracker's network adapter with the same version (FrontendFrameTracker.set_prompt), on the same pair
    tracker = NetworkPredictor(net, prompt=zero, prompt_version=0)
    tracker.set_prompt(torch.from_numpy(tuned.numpy()), 1)
    old = NetworkPredictor(net, prompt=zero, prompt_version=0)
    views = {node.store[k].frame_id: node.store[k] for k in range(3)}
    for a, b, _, (p1, p2) in after:
        t1, t2 = tracker.pair(views[a], views[b])
        for x, y in ((p1.X, t1.X), (p1.C, t1.C), (p1.D, t1.D), (p2.X, t2.X), (p2.C, t2.C)):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
        o1, _ = old.pair(views[a], views[b])  # keyframe 1's old features would give another decode
        assert (o1.X - p1.X).abs().max() > 1e-4
    s = node.summary()
    assert (s["prompt_version"], s["prompt_version_held"], s["prompt_swaps"], s["prompts_refused"]) == (1, 1, 1, 0)
    # stale, non-finite or mis-shaped versions are refused and change nothing
    _deliver(node, PromptVersion(version=1, prompt=np.zeros_like(tuned.numpy()), kf_ids=[]))
    _deliver(node, PromptVersion(version=2, prompt=np.full_like(tuned.numpy(), np.nan), kf_ids=[]))
    _deliver(node, PromptVersion(version=3, prompt=np.zeros((1, 4, 8), np.float32), kf_ids=[]))
    node.step()
    assert node.prompt_version == 1 and node.summary()["prompts_refused"] == 2  # the equal version is not counted
    # after the end of the stream the backend keeps the tracker's last version for its queued keyframes
    _deliver(node, PromptVersion(version=4, prompt=(tuned * 2).numpy(), kf_ids=[]))  # queued, not swapped yet
    _deliver(node, EndOfStream(n_frames=30, n_received=30, prompt_version=1))
    _deliver(node, PromptVersion(version=5, prompt=(tuned * 3).numpy(), kf_ids=[]))
    _deliver(node, _keyframe(3))
    node.step()
    assert {p[2] for p in rec.pairs[len(rec.pairs) - 1:]} == {1}
    s = node.summary()
    assert (s["prompt_version"], s["prompts_after_end"]) == (1, 2)
