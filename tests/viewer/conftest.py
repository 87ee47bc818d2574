"""Fixtures of the viewer tests: synthetic keyframes and a headless Chromium (required when
``ONLINE3R_REQUIRE_BROWSER=1``, as in CI; else tests that need it are skipped when it is missing)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from viewer.browser import find_chromium
from viewer.convert import pose_from_matrix
from viewer.state import KeyframeData

PALETTE = [(150, 0, 200), (0, 190, 200), (0, 90, 255), (120, 200, 0), (255, 0, 200), (110, 60, 20)]
"""Distinct flat colours, one per synthetic keyframe (so a screenshot shows which keyframes are drawn)."""


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def synthetic_keyframe(kf_id: int, *, h: int = 48, w: int = 64, fy: float = 80.0, colour=None,
                       scale: float = 1.0, step: float = 1.6) -> KeyframeData:
    """A keyframe seeing its own tile of a wavy wall 2 m ahead; camera ``kf_id`` sits ``step`` m along x.

    The pointmap is in the camera frame (OpenCV); world points ``T·p`` of neighbouring keyframes form adjacent
    tiles of one wall (1.6 m wide each with the defaults). ``colour`` (RGB) paints the whole image one colour
    (default: ``PALETTE[kf_id]``).
    """
    M = np.eye(4)
    M[:3, :3] = rot_y(0.05 * kf_id) * scale
    M[:3, 3] = [step * kf_id, 0.0, 0.0]
    u, v = np.meshgrid(np.arange(w) - (w - 1) / 2, np.arange(h) - (h - 1) / 2)
    z = 2.0 + 0.1 * np.sin(u / 6.0)
    pts = np.stack([u / fy * z + step * kf_id, v / fy * z, z], axis=-1).astype(np.float32)
    # express the same wall as seen from this camera: p_cam = T^-1 p_world with p_world = pts seen by camera 0
    R, t = M[:3, :3], M[:3, 3]
    pts_cam = ((pts.reshape(-1, 3) - t) @ np.linalg.inv(R).T).reshape(h, w, 3).astype(np.float32)
    conf = (1.0 + np.linspace(0.0, 5.0, h * w).reshape(h, w)).astype(np.float32)
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[:] = colour if colour is not None else PALETTE[kf_id % len(PALETTE)]
    return KeyframeData(kf_id=kf_id, T_world_cam=pose_from_matrix(M), points_cam=pts_cam, conf=conf, rgb=rgb,
                        frame_index=5 * kf_id, fy=fy)


@pytest.fixture(scope="session")
def chromium() -> str:
    """Path of headless Chromium; fails (not skips) when ONLINE3R_REQUIRE_BROWSER=1 and it is missing."""
    path = find_chromium()
    if path is None:
        if os.environ.get("ONLINE3R_REQUIRE_BROWSER") == "1":
            pytest.fail("ONLINE3R_REQUIRE_BROWSER=1 but no chromium found; install Debian's 'chromium'")
        pytest.skip("chromium not installed (set ONLINE3R_REQUIRE_BROWSER=1 to make this a failure)")
    return path


@pytest.fixture
def make_viewer():
    """Factory of viewers on 127.0.0.1 with a free port; all are closed after the test."""
    from viewer.config import ViewerConfig
    from viewer.server import Viewer

    made = []

    def make(**options):
        options.setdefault("port", 0)
        on_command = options.pop("on_command", None)
        v = Viewer(config=ViewerConfig(**options), on_command=on_command)
        made.append(v)
        return v

    yield make
    for v in made:
        v.close()
