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


def write_oracle_run(out, data_dir, *, every: int = 25, size=(256, 192), n_keyframes: int = 10):
    """Write a run folder in ``online3r-app``'s output layout from 7-Scenes frames, the way the oracle predictor
    sees them: pointmap = depth back-projected in the camera frame, pose = ground truth, confidence from depth
    validity. Frames ``0, every, 2*every, ...`` (in file order) become keyframes."""
    import json

    import cv2

    from viewer.convert import pose_from_matrix

    out.mkdir(parents=True, exist_ok=True)
    kdir = out / "keyframes"
    kdir.mkdir(exist_ok=True)
    seq = data_dir / "seq-01"
    colours = sorted(seq.glob("frame-*.color.jpg"))
    K = np.loadtxt(data_dir / "camera-intrinsics.txt")
    w, h = size
    sx, sy = w / 640.0, h / 480.0
    fx, fy, cx, cy = K[0, 0] * sx, K[1, 1] * sy, K[0, 2] * sx, K[1, 2] * sy
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    traj = []
    for n, f in enumerate(colours):
        stem = f.name[: -len(".color.jpg")]
        M = np.loadtxt(seq / f"{stem}.pose.txt")
        T = pose_from_matrix(M)
        traj.append((n / 15.0, T))
        if n % every or n // every >= n_keyframes:
            continue
        bgr = cv2.resize(cv2.imread(str(f)), (w, h), interpolation=cv2.INTER_AREA)
        depth = cv2.resize(cv2.imread(str(seq / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED), (w, h),
                           interpolation=cv2.INTER_NEAREST).astype(np.float32) / 1000.0
        depth[depth > 10] = 0
        pm = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], axis=-1).astype(np.float32)
        conf = np.where(depth > 0, 1.0 + 4.0 / np.maximum(depth, 0.3), 0.0).astype(np.float32)
        i = n // every
        cv2.imwrite(str(kdir / f"{i:06d}.png"), bgr)
        np.savez(kdir / f"{i:06d}.npz", pointmap=pm, conf=conf, T_world_cam=T, timestamp=np.float64(n / 15.0),
                 frame_index=np.int64(n))
    with open(out / "trajectory.txt", "w") as fh:
        fh.write("# online3r trajectory: every frame, T_world_cam\n")
        for t, T in traj:
            fh.write(f"{t:.6f} " + " ".join(f"{x:.9f}" for x in T[:7]) + "\n")
    # only facts of this folder: no speed, solver or tuning figures that nothing measured
    summary = {"frames": len(traj), "keyframes": min(n_keyframes, (len(colours) + every - 1) // every)}
    (out / "summary.json").write_text(json.dumps(summary))
    return out


@pytest.fixture(scope="session")
def redkitchen_run(shared_dir, tmp_path_factory):
    """A run folder (output layout of online3r-app) from 10 real 7-Scenes keyframes (see ``write_oracle_run``)."""
    return write_oracle_run(tmp_path_factory.mktemp("redkitchen_run"), shared_dir / "data" / "7scenes_redkitchen")
