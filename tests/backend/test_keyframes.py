"""The backend's keyframe stores (backend/keyframes.py): over the shared buffer the backend holds no keyframe
arrays (zero-copy views, the solve reads every map in place) and solves exactly as on its own copies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from backend.backend import Backend
from backend.config import BackendConfig
from backend.errors import BackendError
from backend.keyframes import MessageKeyframeStore, SharedKeyframeStore
from frontend.keyframes import Keyframe, KeyframeStore, rgb_to_input
from frontend.predictor import OracleConfig, OraclePredictor
from frontend.synthetic import default_intrinsics
from frontend.tracker import Tracker
from ipc.keyframe_buffer import KeyframeBuffer, default_layout
from ipc.keyframe_reader import KeyframeReader
from tests.backend.scenario import OracleTokens, circle_poses, make_frames

H, W = 36, 48


def _tracked(n_frames: int = 16):
    frames = make_frames(circle_poses(W, turns=0.8))[:n_frames]
    K = default_intrinsics(W, H)
    oracle = OraclePredictor(K, config=OracleConfig(depth_noise=0.01))
    store = KeyframeStore()
    tr = Tracker(oracle, keyframes=store, intrinsics=K)
    for f in frames:
        tr.step(f)
    return frames, K, oracle, store


def _publish(buf: KeyframeBuffer, kf: Keyframe) -> None:
    buf.append(rgb=kf.rgb.numpy(), pointmap=kf.X.reshape(H, W, 3).numpy(),
               conf=kf.average_conf().reshape(H, W).numpy(), n_fused=1, frame_index=kf.frame_id,
               timestamp=kf.timestamp, intrinsics=np.full(4, np.nan), T_world_cam=kf.T_WC.numpy(),
               depth=kf.depth.reshape(H, W).numpy())


def test_shared_store_reads_the_buffer_in_place(tmp_path: Path) -> None:
    frames, _, _, tracked = _tracked(10)
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W, depth=True))
    store = SharedKeyframeStore(KeyframeReader(tmp_path, role="backend"))
    for i in range(len(tracked)):
        _publish(buf, tracked[i])
        store.register(i, frame_id=tracked[i].frame_id, timestamp=tracked[i].timestamp, T_WC=tracked[i].T_WC)
    kf = store[0]
    assert torch.equal(kf.X, tracked[0].X) and torch.equal(kf.rgb, tracked[0].rgb)
    assert torch.equal(kf.img, rgb_to_input(tracked[0].rgb)) and kf.depth.shape == (H, W)
    pts, conf = store.maps(len(store))
    assert pts.shape == (len(tracked), H * W, 3) and conf.shape == (len(tracked), H * W)
    buf.write(0, pointmap=np.full((H, W, 3), 3.0, np.float32))  # the tracker fuses: the store sees it, no copy
    assert float(kf.X.mean()) == 3.0 and float(pts[0].mean()) == 3.0 and float(store[0].X.mean()) == 3.0
    poses = torch.zeros(2, 8, dtype=torch.float64)
    poses[:, 6] = poses[:, 7] = 1.0
    store.set_poses([0, 1], poses)
    np.testing.assert_array_equal(buf.poses()[:2], poses.numpy())
    assert torch.equal(store.poses()[:2], poses)
    with pytest.raises(BackendError, match="only appender"):
        store.append(tracked[0])
    with pytest.raises(BackendError, match="owns keyframe maps"):
        store.update_map(0, tracked[0].map_state())
    with pytest.raises(BackendError, match="arrived, expected"):
        store.register(len(store) + 1, frame_id=0, timestamp=0.0, T_WC=poses[0])
    buf.close()


def test_a_solve_over_the_shared_buffer_equals_one_over_copies_and_copies_nothing(tmp_path: Path) -> None:
    frames, K, oracle, tracked = _tracked(16)
    assert len(tracked) >= 3
    by_id = {f.frame_id: f for f in frames}

    class ByFrameId:  # the oracle needs the full frames (depth, ground truth), looked up by frame id
        def mono(self, view):
            return oracle.mono(by_id[view.frame_id])

        def pair(self, v1, v2):
            return oracle.pair(by_id[v1.frame_id], by_id[v2.frame_id])

    class Tokens:
        def tokens(self, view):
            return OracleTokens(K).tokens(by_id[view.frame_id])

    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W, depth=True))
    shared = SharedKeyframeStore(KeyframeReader(tmp_path, role="backend"))
    copies = MessageKeyframeStore()
    for i in range(len(tracked)):
        kf = tracked[i]
        _publish(buf, kf)
        shared.register(i, frame_id=kf.frame_id, timestamp=kf.timestamp, T_WC=kf.T_WC)
        copies.append(Keyframe(frame_id=kf.frame_id, timestamp=kf.timestamp, rgb=kf.rgb.clone(),
                               img=rgb_to_input(kf.rgb), T_WC=kf.T_WC.clone(), X=kf.X.clone(),
                               C=kf.average_conf().clone(), depth=kf.depth))
    results = []
    for store in (shared, copies):
        be = Backend(predictor=ByFrameId(), keyframes=store, config=BackendConfig(), tokens=Tokens())
        for i in range(len(store)):
            be.add_keyframe(i)
            be.optimise()
        results.append((store.poses().clone(), be._maps.n_copied))
    (p_shared, copied_shared), (p_copies, copied_copies) = results
    torch.testing.assert_close(p_shared, p_copies, rtol=0, atol=1e-12)
    assert copied_shared == 0 and copied_copies >= len(tracked)  # the solve read the buffer in place
    np.testing.assert_allclose(buf.poses(), p_shared.numpy())
    buf.close()


def test_a_device_solve_copies_each_unchanged_map_once_and_derives_no_input(tmp_path: Path, monkeypatch) -> None:
    """A solve that cannot read the buffer in place (float64 here; a GPU solve likewise) keeps every keyframe's map
    in its cache under the keyframe id and the buffer's write counter: over a run of solves each unchanged map is
    copied once and no network input is derived; a fusion into one keyframe recopies that one only; the poses equal
    those of solves that copy every map afresh."""
    import backend.backend as backend_mod
    import backend.keyframes as keyframes_mod

    frames, K, oracle, tracked = _tracked(16)
    by_id = {f.frame_id: f for f in frames}

    class ByFrameId:
        def mono(self, view):
            return oracle.mono(by_id[view.frame_id])

        def pair(self, v1, v2):
            return oracle.pair(by_id[v1.frame_id], by_id[v2.frame_id])

    class Tokens:
        def tokens(self, view):
            return OracleTokens(K).tokens(by_id[view.frame_id])

    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=H, width=W, depth=True))
    for i in range(len(tracked)):
        _publish(buf, tracked[i])
    stores, backends = [], []
    for _ in range(2):  # cached; afresh (a new cache before every solve)
        store = SharedKeyframeStore(KeyframeReader(tmp_path, role="backend"))
        for i in range(len(tracked)):
            store.register(i, frame_id=tracked[i].frame_id, timestamp=tracked[i].timestamp, T_WC=tracked[i].T_WC)
        stores.append(store)
        backends.append(Backend(predictor=ByFrameId(), keyframes=store, config=BackendConfig(), tokens=Tokens(),
                                dtype=torch.float64))
    cached, afresh = backends
    n = len(tracked)
    assert n >= 3
    encodes = []
    real = keyframes_mod.rgb_to_input

    def solve_both() -> None:
        monkeypatch.setattr(keyframes_mod, "rgb_to_input", lambda rgb: encodes.append(1) or real(rgb))
        cached.optimise()
        afresh._maps = backend_mod._MapCache()
        afresh.optimise()
        monkeypatch.setattr(keyframes_mod, "rgb_to_input", real)
        torch.testing.assert_close(stores[0].poses(), stores[1].poses(), rtol=0, atol=0)

    for i in range(n):
        cached.add_keyframe(i)
        afresh.add_keyframe(i)
        solve_both()
    solves = cached.n_solves
    assert solves >= 2
    assert cached._maps.n_copied == n  # each map once (copying every map at every solve: n x solves)
    assert not encodes  # no keyframe object, no network input, in a solve
    buf.write(1, pointmap=tracked[1].X.reshape(H, W, 3).numpy() * 1.01, n_fused=2)  # the tracker fuses into 1
    solve_both()
    assert cached._maps.n_copied == n + 1
    torch.testing.assert_close(cached._maps.points[1].float(), tracked[1].X.reshape(-1, 3) * 1.01)
    buf.close()
