import numpy as np
import pytest

from ipc.keyframe_buffer import KeyframeBuffer, default_layout
from ipc.schema import (
    Control,
    Finished,
    KeyframeAdded,
    KeyframeUpdated,
    PosesUpdated,
    TrackingState,
    TuningStats,
    decode,
    encode,
)
from ipc.worker_link import Node
from tests.viewer.conftest import synthetic_keyframe
from viewer.controls import Command
from viewer.live import LiveViewer


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _wire(msg):
    """Send through the real encoding, as the bus does (arrays become views on the received frames)."""
    return decode([bytes(f) if not isinstance(f, bytes) else f for f in encode(msg)])


def _kf_msg(i, *, with_arrays=True):
    kf = synthetic_keyframe(i)
    arrays = dict(rgb=kf.rgb, pointmap=kf.points_cam, conf=kf.conf) if with_arrays else {}
    return kf, _wire(KeyframeAdded(kf_id=i, frame_index=5 * i, timestamp=0.1 * i, T_world_cam=kf.T_world_cam,
                                   intrinsics=[80.0, 80.0, 31.5, 23.5], **arrays))


def _track(i, T, *, state="tracking", n_kf=1, version=0):
    return _wire(TrackingState(index=i, timestamp=i / 30, state=state, T_world_cam=T, kf_id=0,
                               T_kf_cam=np.r_[0, 0, 0, 0, 0, 0, 1, 1.0], is_keyframe=False, n_keyframes=n_kf,
                               prompt_version=version))


def test_is_a_node_and_draws_the_newest_state_only(make_viewer):
    clock = Clock()
    live = LiveViewer(make_viewer(conf_percentile=0.0, max_update_hz=10.0), clock=clock)
    assert isinstance(live, Node) and live.ROLE == "viewer"
    kf, msg = _kf_msg(0)
    assert live.handle(msg) == []
    for i in range(20):  # 20 frames arrive between two draws
        T = kf.T_world_cam.copy()
        T[0] += 0.01 * i
        clock.t += 0.001
        live.handle(_track(i, T))
    assert live.step() == []
    v = live.viewer
    assert v.scene.keyframe_ids == [0] and v.scene.shown_points() == 48 * 64
    assert live.counters.frames_seen == 20 and live.counters.frames_drawn == 1
    assert v.server.scene.get_handle_by_name("/current").position[0] == pytest.approx(kf.T_world_cam[0] + 0.19)
    assert v.server.scene.get_handle_by_name("/trajectory").points.shape == (19, 2, 3)  # every frame on the path
    assert live.panels_stats().frames == 20
    assert live.panels_stats().fps == pytest.approx(19 / 0.019, rel=1e-6)
    # rate limit: nothing new is drawn before 1/max_update_hz has passed
    live.handle(_track(20, kf.T_world_cam))
    clock.t += 0.01
    live.step()
    assert live.counters.frames_drawn == 1
    clock.t += 0.1
    live.step()
    assert live.counters.frames_drawn == 2
    draws = live.counters.draws
    clock.t += 1.0
    live.step()  # nothing pending: no draw
    assert live.counters.draws == draws


def test_poses_updates_tuning_and_controls(make_viewer):
    clock = Clock()
    live = LiveViewer(make_viewer(conf_percentile=0.0), clock=clock)
    kfs = []
    for i in range(3):
        kf, msg = _kf_msg(i)
        kfs.append(kf)
        live.handle(msg)
    T = np.stack([k.T_world_cam for k in kfs])
    T1 = T.copy()
    T1[:, 1] += 0.5
    T2 = T.copy()
    T2[:, 1] += 1.0
    live.handle(_wire(PosesUpdated(version=1, kf_ids=np.arange(3), T_world_cam=T1)))
    live.handle(_wire(PosesUpdated(version=2, kf_ids=np.arange(3), T_world_cam=T2, n_relocalisations=1)))
    live.handle(_wire(TuningStats(version=1, step=1, losses={"local": 0.7, "global": 0.2, "note": "x"})))
    live.handle(_wire(Control(paused=True)))
    clock.t += 1
    live.step()
    v = live.viewer
    np.testing.assert_allclose(v.scene.keyframe_pose(2), T2[2])  # newest solve wins
    assert v.panels.tuning_points == 1
    assert [s["label"] for s in v.panels._plot.series] == ["keyframes", "local", "global"]
    s = live.panels_stats()
    assert (s.backend_iterations, s.relocalisations, s.prompt_version, s.paused) == (2, 1, 1, True)
    assert v.controls.pause_button.label == "Resume"
    # fused pointmap update for keyframe 1
    pm = kfs[1].points_cam.copy()
    pm[:, :32] = 0
    live.handle(_wire(KeyframeUpdated(kf_id=1, n_fused=2, pointmap=pm, conf=kfs[1].conf)))
    clock.t += 1
    live.step()
    assert v.scene.shown_points() == 3 * 48 * 64 - 48 * 32
    # browser commands come back out of step() as Control messages
    live.on_command(Command(name="resume"))
    live.on_command(Command(name="tuning_off"))
    out = live.step()
    assert [(m.paused, m.tuning) for m in out] == [(False, None), (None, False)]
    assert live.step() == []
    live.handle(_wire(Finished(role="tracker", summary={})))
    clock.t += 1
    live.step()
    assert "finished" in v.panels._stats_md.content
    assert live.summary()["keyframes_drawn"] == 4 and live.summary()["url"] == v.url


def test_lost_frames_hide_the_current_camera(make_viewer):
    clock = Clock()
    live = LiveViewer(make_viewer(), clock=clock)
    kf, msg = _kf_msg(0)
    live.handle(msg)
    live.handle(_track(0, kf.T_world_cam))
    clock.t += 1
    live.step()
    live.handle(_track(1, kf.T_world_cam, state="lost"))
    clock.t += 1
    live.step()
    assert not live.viewer.server.scene.get_handle_by_name("/current").visible


def test_keyframes_without_arrays_are_read_from_the_shared_buffer(make_viewer, tmp_path):
    buf = KeyframeBuffer.create(tmp_path, fields=default_layout(height=48, width=64), chunk_slots=2)
    kfs = [synthetic_keyframe(i) for i in range(3)]
    for i, kf in enumerate(kfs):
        buf.append(rgb=kf.rgb, pointmap=kf.points_cam, conf=kf.conf, n_fused=np.int64(1),
                   frame_index=np.int64(5 * i), timestamp=np.float64(i), intrinsics=np.array([80, 80, 31.5, 23.5]),
                   T_world_cam=kf.T_world_cam)
    clock = Clock()
    live = LiveViewer(make_viewer(conf_percentile=0.0), keyframe_buffer=str(tmp_path), clock=clock)
    for i in range(3):
        live.handle(_kf_msg(i, with_arrays=False)[1])
    live.handle(_kf_msg(7, with_arrays=False)[1])  # not in the buffer: skipped with a warning, no crash
    clock.t += 1
    live.step()
    v = live.viewer
    assert v.scene.keyframe_ids == [0, 1, 2]
    pts, _ = v.scene.world_points()
    assert len(pts) == 3 * 48 * 64
    pm = kfs[0].points_cam.copy()
    pm[:10] = 0
    buf.write(0, pointmap=pm)
    live.handle(_wire(KeyframeUpdated(kf_id=0, n_fused=2)))  # arrays only in the buffer
    clock.t += 1
    live.step()
    assert v.scene.shown_points() == 3 * 48 * 64 - 10 * 64
    live.close()
    buf.unlink()


def test_malformed_messages_are_skipped_not_fatal(make_viewer):
    clock = Clock()
    live = LiveViewer(make_viewer(conf_percentile=0.0), clock=clock)
    kf = synthetic_keyframe(0)
    live.handle(_wire(KeyframeAdded(kf_id=0, frame_index=0, timestamp=0.0, T_world_cam=kf.T_world_cam,
                                    rgb=kf.rgb[:10], pointmap=kf.points_cam, conf=kf.conf)))  # image of another size
    live.handle(_kf_msg(1)[1])
    live.handle(_track(3, np.zeros(8)))  # a zero quaternion
    live.handle(_wire(PosesUpdated(version=1, kf_ids=np.array([1]), T_world_cam=np.full((1, 8), np.nan))))
    clock.t += 1
    live.step()
    assert live.viewer.scene.keyframe_ids == [1]
    assert live.counters.rejected == 3
    live.handle(_track(4, synthetic_keyframe(1).T_world_cam))  # and it keeps drawing afterwards
    clock.t += 1
    live.step()
    assert live.viewer.server.scene.get_handle_by_name("/current").visible


def test_backend_pose_received_before_the_keyframe_wins(make_viewer):
    clock = Clock()
    live = LiveViewer(make_viewer(), clock=clock)
    kf, msg = _kf_msg(0)
    T = kf.T_world_cam.copy()
    T[2] += 1.0
    live.handle(_wire(PosesUpdated(version=1, kf_ids=np.array([0]), T_world_cam=T[None])))
    live.handle(msg)
    clock.t += 1
    live.step()
    np.testing.assert_allclose(live.viewer.scene.keyframe_pose(0), T)


@pytest.mark.parametrize("wait_s", [0.0, 30.0])
def test_first_browser_asks_for_the_start_only_when_the_run_waits_for_one(make_viewer, wait_s):
    live = LiveViewer(make_viewer(wait_for_browser_s=wait_s))
    assert live.step() == []  # no browser yet
    live.viewer.n_clients = lambda: 1  # a browser has the page open
    first, second = live.step(), live.step()
    assert first == ([Control(paused=False)] if wait_s else [])
    assert second == []  # asked once; a later pause from the browser is never overridden
    assert live.counters.clients_max == 1
