"""The viewer process in a real run setup: broker, spawned worker, handshake, live messages, browser, shutdown."""

from __future__ import annotations

import multiprocessing as mp
import time
from types import SimpleNamespace

import numpy as np
import pytest

from ipc.config import ConfigError, from_plain
from ipc.schema import Control, Finished, Hello, KeyframeAdded, Ready, Shutdown, TrackingState, TuningStats, WorkerError
from ipc.transport import Broker, BusClient, Endpoints, make_runtime_dir, wait_for
from ipc.worker_link import WorkerSpec
from tests.viewer.conftest import PALETTE, synthetic_keyframe
from tests.viewer.pixels import count_colour, load_rgb
from viewer.config import ViewerConfig
from viewer.errors import ViewerError
from viewer.worker import run_worker


def _entry(spec: WorkerSpec) -> None:
    raise SystemExit(run_worker(spec))


@pytest.fixture
def viewer_process(tmp_path, request):
    eps = Endpoints.ipc(make_runtime_dir(tmp_path))
    broker = Broker(eps)
    app = BusClient(eps, subscribe=[Ready, Control, Finished, WorkerError])
    options = {"enabled": True, "host": "127.0.0.1", "port": 0, "max_update_hz": 20.0, "conf_percentile": 0.0,
               "point_size": 0.03, **getattr(request, "param", {})}
    spec = WorkerSpec(role="viewer", run_id="v1", endpoints=eps, heartbeat_s=0.2, handshake_timeout_s=60,
                      config=SimpleNamespace(viewer=ViewerConfig(**options)))
    proc = mp.get_context("spawn").Process(target=_entry, args=(spec,))
    proc.start()
    ready = None
    deadline = time.monotonic() + 60
    while ready is None and time.monotonic() < deadline:
        app.publish(Hello(run_id="v1"))
        m = app.recv(0.1)
        if isinstance(m, Ready) and m.role == "viewer":
            ready = m
    try:
        assert ready is not None, "the viewer process never answered Hello"
        yield app, proc, ready.info["url"]
    finally:
        if proc.is_alive():
            proc.terminate()
        proc.join(10)
        app.close()
        broker.close()


def _publish_run(app, n_kf=3):
    for i in range(n_kf):
        kf = synthetic_keyframe(i)
        app.publish(KeyframeAdded(kf_id=i, frame_index=5 * i, timestamp=0.2 * i, T_world_cam=kf.T_world_cam,
                                  rgb=kf.rgb, pointmap=kf.points_cam, conf=kf.conf, intrinsics=[80, 80, 31.5, 23.5]))
        for j in range(5):
            T = kf.T_world_cam.copy()
            T[0] += 0.2 * j
            app.publish(TrackingState(index=5 * i + j, timestamp=(5 * i + j) / 30, state="tracking", T_world_cam=T,
                                      kf_id=i, T_kf_cam=np.r_[0, 0, 0, 0, 0, 0, 1, 1.0], is_keyframe=j == 0,
                                      n_keyframes=i + 1))
        app.publish(TuningStats(version=i + 1, step=i + 1, losses={"local": 1.0 / (i + 1)}))


def _shutdown(app, proc):
    app.publish(Shutdown(reason="done"))
    fin = wait_for(app, [Finished], timeout_s=30, predicate=lambda m: m.role == "viewer")
    proc.join(30)
    assert fin is not None and proc.exitcode == 0
    return fin.summary


def test_worker_draws_the_stream_and_finishes(viewer_process):
    app, proc, url = viewer_process
    assert url.startswith("http://127.0.0.1:")
    _publish_run(app)
    time.sleep(1.0)
    summary = _shutdown(app, proc)
    assert summary["keyframes_drawn"] == 3
    assert summary["frames_seen"] == 15
    assert 1 <= summary["frames_drawn"] <= 15  # newest-only: some frames may be skipped, never queued
    assert summary["url"] == url
    assert summary["clients_max"] == 0


@pytest.mark.browser
def test_live_page_shows_the_map_and_pause_reaches_the_bus(viewer_process, chromium, tmp_path):
    from viewer.browser import Browser, png_to_rgb

    app, proc, url = viewer_process
    _publish_run(app)
    with Browser(width=1280, height=900, chromium=chromium) as b:
        b.open(url)
        def all_drawn(png):
            img = png_to_rgb(png)
            return all(count_colour(img, PALETTE[i], x1=840) > 300 for i in range(3))

        img = load_rgb(b.screenshot(tmp_path / "live.png", wait_text=("backend iterations", "last keyframe"),
                                    until=all_drawn))
        for i in range(3):
            assert count_colour(img, PALETTE[i], x1=840) > 300, f"keyframe {i} not drawn"
        assert b.click_button("Pause"), "no enabled Pause button on the live page"
        ctl = wait_for(app, [Control], timeout_s=20, predicate=lambda m: m.paused is True)
        assert ctl is not None, "clicking Pause in the browser sent no Control(paused=True)"
    assert _shutdown(app, proc)["clients_max"] == 1


@pytest.mark.browser
@pytest.mark.parametrize("viewer_process", [{"wait_for_browser_s": 60.0}], indirect=True)
def test_a_run_waiting_for_a_browser_is_started_when_one_opens_the_page(viewer_process, chromium):
    from viewer.browser import Browser

    app, proc, url = viewer_process
    assert wait_for(app, [Control], timeout_s=1.5) is None  # nobody looking yet: no start
    with Browser(width=640, height=480, chromium=chromium) as b:
        b.open(url)
        ctl = wait_for(app, [Control], timeout_s=60, predicate=lambda m: m.paused is False)
        assert ctl is not None, "the viewer did not ask for the start when a browser opened the page"
    assert _shutdown(app, proc)["clients_max"] == 1


def test_viewer_section_of_a_run_config():
    cfg = from_plain(ViewerConfig, {"enabled": True, "host": "0.0.0.0", "port": 9000, "max_points": 5},
                     path="viewer")
    assert (cfg.host, cfg.port, cfg.max_points) == ("0.0.0.0", 9000, 5)
    assert from_plain(ViewerConfig, {}).host == "127.0.0.1"
    with pytest.raises(ConfigError, match="viewer.port: viewer port must be"):
        from_plain(ViewerConfig, {"port": 70000}, path="viewer")
    with pytest.raises(ConfigError, match="unknown config key 'viewer.viewer_port'"):  # no such key anywhere
        from_plain(ViewerConfig, {"viewer_port": 9000}, path="viewer")
    with pytest.raises(ViewerError):
        ViewerConfig(port=70000)
