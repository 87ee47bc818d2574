"""The page as a browser shows it: headless Chromium screenshots (needs Debian's chromium; see conftest)."""

import time

import numpy as np
import pytest

from tests.viewer.conftest import PALETTE, synthetic_keyframe
from tests.viewer.pixels import count_colour, load_rgb
from viewer import convert
from viewer.browser import Browser, png_to_rgb
from viewer.ply import read_ply
from viewer.state import FrameData, RunStats, TuningSample

pytestmark = pytest.mark.browser

W, H = 1280, 900
PANEL_X = 840  # the control panel occupies the right ~400 px
YELLOW = (255, 220, 0)


def _feed(v, ids):
    for i in ids:
        kf = synthetic_keyframe(i)
        v.add_keyframe(kf)
        v.add_tuning(TuningSample(keyframe=i + 1, terms={"local": 1.0 / (i + 1), "global": 0.3}, prompt_version=i))
        v.set_frame(FrameData(index=5 * i, T_world_cam=kf.T_world_cam, rgb=np.full((96, 128, 3), YELLOW, np.uint8)))
    v.set_stats(RunStats(fps=20.0, frames=5 * len(ids), keyframes=len(ids), prompt_version=max(ids)))


READY = ("backend iterations", "last keyframe")


def shows(ids, min_pixels=1000):
    """Screenshot condition: every keyframe in ``ids`` is drawn (its colour covers ``min_pixels`` in the 3D view)."""
    def check(png):
        img = png_to_rgb(png)
        return all(count_colour(img, PALETTE[i], x1=PANEL_X) > min_pixels for i in ids)
    return check


def test_points_and_panels_are_drawn_and_a_late_browser_gets_the_whole_map(make_viewer, chromium, tmp_path):
    v = make_viewer(conf_percentile=0.0, point_size=0.03)
    joined = []
    v.server.on_client_connect(lambda client: joined.append(client.client_id))
    _feed(v, [0, 1])
    v.frame_map()
    with Browser(width=W, height=H, chromium=chromium) as early:
        early.open(v.url)
        first = load_rgb(early.screenshot(tmp_path / "first.png", wait_text=READY, until=shows([0, 1], 2000)))
        for i in (0, 1):
            assert count_colour(first, PALETTE[i], x1=PANEL_X) > 2000, f"keyframe {i} not drawn in the first browser"
        assert count_colour(first, PALETTE[2], x1=PANEL_X) < 50

        # the map grows and moves; a browser that joins now must see all of it, the early one must follow
        _feed(v, [2, 3, 4])
        T0 = v.scene.keyframe_pose(0)
        T0[1] -= 0.3
        v.set_poses({0: T0})
        v.frame_map(move_clients=True)
        with Browser(width=W, height=H, chromium=chromium) as late_browser:
            late_browser.open(v.url)
            late = load_rgb(late_browser.screenshot(tmp_path / "late.png", wait_text=READY + ("Display",),
                                                    until=shows(range(5))))
        again = load_rgb(early.screenshot(tmp_path / "again.png", wait_text=READY, until=shows(range(5))))

        # clicking a frustum flies that browser's camera to the keyframe; follow mode tracks the current camera
        (client,) = v.server.get_clients().values()
        v.scene.fly_to(client, 3)
        np.testing.assert_allclose(client.camera.position, v.scene.keyframe_pose(3)[:3], atol=1e-6)
        assert np.allclose(client.camera.wxyz, convert.node_pose(v.scene.keyframe_pose(3)).wxyz, atol=1e-6) or \
            np.allclose(client.camera.wxyz, -convert.node_pose(v.scene.keyframe_pose(3)).wxyz, atol=1e-6)
        v.scene.set_follow(True)
        T = v.scene.keyframe_pose(1)
        v.set_frame(FrameData(index=100, T_world_cam=T))
        look = client.camera.look_at - client.camera.position
        forward = convert.rotation_matrix(convert.node_pose(T).wxyz)[:, 2]
        assert float(look @ forward) / np.linalg.norm(look) > 0.8  # looking along the current camera
        assert np.linalg.norm(client.camera.position - T[:3]) < 1.0  # just behind it

        # "Export PLY" in the browser downloads the drawn map
        early.allow_downloads(tmp_path / "downloads")
        assert early.click_button("Export PLY")
        got = tmp_path / "downloads" / "online3r_map.ply"
        deadline = time.monotonic() + 30
        while not got.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        pts, cols = read_ply(got)
        assert len(pts) == v.scene.shown_points() == 5 * 48 * 64
    assert len(set(joined)) == 2, f"expected two distinct browser clients, saw {joined}"
    for name, img in (("late", late), ("early", again)):
        for i in range(5):
            assert count_colour(img, PALETTE[i], x1=PANEL_X) > 1000, f"{name} browser misses keyframe {i}"
    # panels: current frame (yellow), last keyframe image (keyframe 4's colour), loss plot (red line)
    assert count_colour(late, YELLOW, tol=25, x0=PANEL_X) > 1500, "current-frame image missing from the panel"
    assert count_colour(late, PALETTE[4], tol=25, x0=PANEL_X) > 1500, "last-keyframe image missing from the panel"
    assert count_colour(late, (214, 39, 40), tol=40, x0=PANEL_X) > 50, "tuning-loss plot missing from the panel"
    # the panel is light with dark text (statistics, labels)
    panel = late[:, PANEL_X + 20:W - 20].astype(int).sum(axis=-1)
    assert (panel > 700).mean() > 0.5 and (panel < 200).sum() > 500
