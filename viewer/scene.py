"""The 3D scene of the viewer: keyframe clouds, camera frustums, trajectory and current camera, on a viser server.

``MapScene`` is a component with plain methods; the worker (live run) and ``online3r-view`` (finished run) call
them. Everything goes through ``server.scene``, whose messages viser keeps and replays, so a browser that joins
late gets the whole scene.

Layout of the scene tree: ``/keyframes/<id>`` is a frame placed at the keyframe's pose (rotation and
translation); under it ``points`` is the keyframe's cloud in its own camera frame with the pose's Sim(3) scale,
and ``frustum`` its camera drawn with the keyframe thumbnail. A backend pose update therefore only moves the
frame node (a few bytes), never re-sends points. ``/trajectory`` is the tracked camera path and ``/current`` the
newest camera.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import viser

from viewer import convert, thinning
from viewer.config import ViewerConfig
from viewer.errors import ViewerError
from viewer.state import FrameData, KeyframeData

KEYFRAME_COLOUR = (235, 140, 30)
"""Frustum colour of keyframes (orange)."""
CURRENT_COLOUR = (220, 30, 60)
"""Frustum colour of the current camera (red)."""
TRAJECTORY_COLOUR = (40, 170, 70)
"""Colour of the trajectory polyline (green)."""
MAX_TRAJECTORY_VERTICES = 2000
"""Most positions drawn on the trajectory polyline."""


@dataclass
class _Keyframe:
    """Viewer-side copy of one keyframe and its scene handles."""

    points: np.ndarray  # [N, 3] float32, camera frame
    conf: np.ndarray  # [N] float32
    rgb: np.ndarray  # [N, 3] uint8
    order: np.ndarray  # [N] draw order
    pose: np.ndarray  # [8] Sim(3) T_world_cam
    node: viser.FrameHandle
    cloud: viser.PointCloudHandle | None = None
    frustum: viser.CameraFrustumHandle | None = None
    shown: np.ndarray | None = None  # indices currently drawn
    conf_rgb: np.ndarray | None = None  # [N, 3] uint8 confidence colours, computed on demand


def estimate_fy(points_cam: np.ndarray) -> float | None:
    """Vertical focal length in pixels implied by a camera-frame pointmap ``[H, W, 3]`` (median of ``(v-cy)·z/y``).

    Assumes the principal point at the image centre; returns None when too few points have a usable ``y / z``.
    """
    h = points_cam.shape[0]
    v = np.arange(h, dtype=np.float64)[:, None] - (h - 1) / 2.0
    y = points_cam[..., 1].astype(np.float64)
    z = points_cam[..., 2].astype(np.float64)
    ok = np.isfinite(y) & np.isfinite(z) & (z > 1e-6) & (np.abs(v) > h / 8) & (np.abs(y) > 1e-9)
    if ok.sum() < 16:
        return None
    f = np.broadcast_to(v, y.shape)[ok] * z[ok] / y[ok]
    f = f[f > 0]
    return float(np.median(f)) if f.size >= 16 else None


class MapScene:
    """The live map drawn in the browser. Thread-safe: GUI callbacks and the worker loop may call it concurrently."""

    def __init__(self, server: viser.ViserServer, *, config: ViewerConfig) -> None:
        """Draw into ``server.scene``; ``config`` gives the initial display options (validated here)."""
        self._server = server
        self._cfg = config.validate()
        self._lock = threading.RLock()
        self._kfs: dict[int, _Keyframe] = {}
        self._quota = config.max_points
        self._colour_mode = config.colour_mode
        self._percentile = float(config.conf_percentile)
        self._voxel = float(config.voxel_size)
        self._point_size = float(config.point_size)
        self._max_points = int(config.max_points)
        self._follow = bool(config.follow_camera)
        self._show_frustums = True
        self._trajectory: viser.LineSegmentsHandle | None = None
        self._current: viser.CameraFrustumHandle | None = None
        self._current_pose: np.ndarray | None = None
        self._fov_aspect = (np.deg2rad(60.0), 4.0 / 3.0)
        server.scene.add_frame("/keyframes", show_axes=False)

    # ----------------------------------------------------------------------------------------------------- queries

    @property
    def keyframe_ids(self) -> list[int]:
        """Ids of the keyframes in the scene, ascending."""
        with self._lock:
            return sorted(self._kfs)

    def shown_points(self) -> int:
        """Number of map points currently drawn, all keyframes together."""
        with self._lock:
            return int(sum(0 if k.shown is None else len(k.shown) for k in self._kfs.values()))

    def keyframe_pose(self, kf_id: int) -> np.ndarray:
        """Current Sim(3) ``[8]`` pose of a keyframe; raises ``ViewerError`` for an unknown id."""
        with self._lock:
            if kf_id not in self._kfs:
                raise ViewerError(f"unknown keyframe id {kf_id}; known: {sorted(self._kfs)[:10]}...")
            return self._kfs[kf_id].pose.copy()

    def world_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The drawn map in the world frame: points ``[N, 3]`` float32 and image colours ``[N, 3]`` uint8."""
        with self._lock:
            pts, cols = [], []
            for k in self._kfs.values():
                if k.shown is None or len(k.shown) == 0:
                    continue
                pts.append(convert.transform_points(k.pose, k.points[k.shown]))
                cols.append(k.rgb[k.shown])
            if not pts:
                return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
            return np.concatenate(pts), np.concatenate(cols)

    def world_sample(self, n: int) -> np.ndarray:
        """About ``n`` of the drawn points in the world frame, ``[M, 3]`` float32 (for framing the view)."""
        with self._lock:
            total = self.shown_points()
            if total == 0:
                return np.zeros((0, 3), np.float32)
            step = max(1, total // max(n, 1))
            parts = [convert.transform_points(k.pose, k.points[k.shown[::step]])
                     for k in self._kfs.values() if k.shown is not None and len(k.shown)]
            return np.concatenate(parts)

    # ------------------------------------------------------------------------------------------------- keyframes

    def set_keyframe(self, kf: KeyframeData) -> None:
        """Add a keyframe, or replace the cloud and image of one already shown (same ``kf_id``)."""
        kf.validate()
        pts = np.ascontiguousarray(np.asarray(kf.points_cam, dtype=np.float32).reshape(-1, 3))
        conf = np.ascontiguousarray(np.asarray(kf.conf, dtype=np.float32).reshape(-1))
        rgb = np.ascontiguousarray(np.asarray(kf.rgb).reshape(-1, 3))
        pose = np.asarray(kf.T_world_cam, dtype=np.float64).reshape(8)
        np_pose = convert.node_pose(pose)
        h, w = kf.points_cam.shape[:2]
        fy = kf.fy if kf.fy is not None else estimate_fy(np.asarray(kf.points_cam))
        fov = convert.vertical_fov(fy=fy, height=h) if fy else float(np.deg2rad(60.0))
        thumb = convert.resize_longest(np.asarray(kf.rgb), self._cfg.thumbnail_side)
        name = f"/keyframes/{kf.kf_id}"
        with self._lock:
            self._fov_aspect = (fov, w / h)
            old = self._kfs.get(kf.kf_id)
            node = old.node if old is not None else self._server.scene.add_frame(name, show_axes=False)
            node.wxyz, node.position = np_pose.wxyz, np_pose.position
            entry = _Keyframe(points=pts, conf=conf, rgb=rgb, order=thinning.draw_order(len(pts),
                              seed=self._cfg.seed * 1_000_003 + kf.kf_id), pose=pose, node=node)
            if old is not None and old.cloud is not None:
                old.cloud.remove()
            if old is not None and old.frustum is not None:
                old.frustum.remove()
            entry.frustum = self._server.scene.add_camera_frustum(
                f"{name}/frustum", fov=fov, aspect=w / h, scale=self._cfg.frustum_scale, color=KEYFRAME_COLOUR,
                image=thumb, format="jpeg", jpeg_quality=80, thickness=self._cfg.frustum_scale * 0.04,
                visible=self._show_frustums)
            kf_id = kf.kf_id
            entry.frustum.on_click(lambda event, kf_id=kf_id: self.fly_to(event.client, kf_id))
            self._kfs[kf.kf_id] = entry
            quota = thinning.per_keyframe_quota(max_points=self._max_points, n_keyframes=len(self._kfs))
            if quota != self._quota:
                self._quota = quota
                self._redraw_all()
            else:
                self._draw_cloud(entry, name)

    def update_cloud(self, kf_id: int, *, points_cam: np.ndarray, conf: np.ndarray) -> bool:
        """Replace a keyframe's pointmap ``[H, W, 3]`` and confidence ``[H, W]`` (after fusion); pose and image stay.

        Returns False for an unknown keyframe. Raises ``ViewerError`` if the size differs from the keyframe's.
        """
        with self._lock:
            k = self._kfs.get(kf_id)
            if k is None:
                return False
            pts = np.asarray(points_cam, dtype=np.float32)
            c = np.asarray(conf, dtype=np.float32)
            if pts.shape[-1:] != (3,) or pts.reshape(-1, 3).shape[0] != len(k.points) or c.size != len(k.points):
                raise ViewerError(f"keyframe {kf_id}: updated pointmap {pts.shape} / conf {c.shape} do not match "
                                  f"its {len(k.points)} pixels")
            k.points = np.ascontiguousarray(pts.reshape(-1, 3))
            k.conf = np.ascontiguousarray(c.reshape(-1))
            k.conf_rgb = None
            self._draw_cloud(k, f"/keyframes/{kf_id}")
            return True

    def remove_keyframe(self, kf_id: int) -> None:
        """Remove a keyframe's cloud and frustum (no-op for an unknown id)."""
        with self._lock:
            k = self._kfs.pop(kf_id, None)
            if k is not None:
                k.node.remove()

    def set_poses(self, poses: Mapping[int, np.ndarray]) -> int:
        """Move keyframes to new Sim(3) ``[8]`` poses (``{kf_id: T_world_cam}``); unknown ids are ignored.

        Only keyframes whose pose changed are touched. Returns how many moved.
        """
        moved = 0
        with self._lock:
            for kf_id, T in poses.items():
                k = self._kfs.get(int(kf_id))
                if k is None:
                    continue
                T = np.asarray(T, dtype=np.float64).reshape(8)
                if np.array_equal(T, k.pose):
                    continue
                p = convert.node_pose(T)
                old_scale = k.pose[7]
                k.pose = T
                k.node.wxyz, k.node.position = p.wxyz, p.position
                if k.cloud is not None and p.scale != old_scale:
                    k.cloud.scale = p.scale
                    if self._voxel > 0:  # voxel edge is in world units: re-thin at the new scale
                        self._draw_cloud(k, f"/keyframes/{kf_id}")
                moved += 1
        return moved

    # ----------------------------------------------------------------------------------------- display options

    def set_colour_mode(self, mode: str) -> None:
        """Colour points by ``"image"`` or ``"confidence"``."""
        if mode not in ("image", "confidence"):
            raise ViewerError(f"colour mode must be 'image' or 'confidence', got {mode!r}")
        with self._lock:
            if mode != self._colour_mode:
                self._colour_mode = mode
                for k in self._kfs.values():
                    if k.cloud is not None and k.shown is not None:
                        k.cloud.colors = self._colours(k)[k.shown]

    def set_conf_percentile(self, percentile: float) -> None:
        """Hide the lowest ``percentile`` percent (0..100) of each keyframe's points by confidence."""
        if not 0.0 <= percentile < 100.0:
            raise ViewerError(f"confidence percentile must be in [0, 100), got {percentile}")
        with self._lock:
            if percentile != self._percentile:
                self._percentile = float(percentile)
                self._redraw_all()

    def set_voxel_size(self, voxel: float) -> None:
        """Keep one point per voxel of edge ``voxel`` world units (0 = off)."""
        if voxel < 0:
            raise ViewerError(f"voxel size must be >= 0, got {voxel}")
        with self._lock:
            if voxel != self._voxel:
                self._voxel = float(voxel)
                self._redraw_all()

    def set_max_points(self, max_points: int) -> None:
        """Cap the total number of drawn points."""
        if max_points < 1:
            raise ViewerError(f"max_points must be >= 1, got {max_points}")
        with self._lock:
            self._max_points = int(max_points)
            self._quota = thinning.per_keyframe_quota(max_points=self._max_points, n_keyframes=len(self._kfs))
            self._redraw_all()

    def set_point_size(self, size: float) -> None:
        """Point size in world units."""
        if size <= 0:
            raise ViewerError(f"point size must be > 0, got {size}")
        with self._lock:
            self._point_size = float(size)
            for k in self._kfs.values():
                if k.cloud is not None:
                    k.cloud.point_size = self._point_size

    def set_frustums_visible(self, visible: bool) -> None:
        """Show or hide the keyframe frustums."""
        with self._lock:
            self._show_frustums = bool(visible)
            for k in self._kfs.values():
                if k.frustum is not None:
                    k.frustum.visible = self._show_frustums

    def set_follow(self, follow: bool) -> None:
        """Make every browser's camera follow the current camera (True) or leave it free (False)."""
        with self._lock:
            self._follow = bool(follow)
            if self._follow and self._current_pose is not None:
                self._follow_all()

    # -------------------------------------------------------------------------------------- trajectory, camera

    def set_trajectory(self, positions: np.ndarray) -> None:
        """Draw the camera path through world positions ``[N, 3]`` (camera centres, in order).

        Long paths are drawn through at most ``MAX_TRAJECTORY_VERTICES`` evenly spaced positions (first and last
        kept), so that a long run does not resend megabytes per update.
        """
        pos = np.asarray(positions, np.float64).reshape(-1, 3)
        if len(pos) > MAX_TRAJECTORY_VERTICES:
            pos = pos[np.unique(np.linspace(0, len(pos) - 1, MAX_TRAJECTORY_VERTICES).round().astype(int))]
        seg = convert.polyline_segments(pos)
        with self._lock:
            if len(seg) == 0:
                if self._trajectory is not None:
                    self._trajectory.visible = False
                return
            if self._trajectory is None:
                self._trajectory = self._server.scene.add_line_segments(
                    "/trajectory", seg, TRAJECTORY_COLOUR, thickness=self._cfg.frustum_scale * 0.06)
            else:
                self._trajectory.points = seg
                self._trajectory.visible = True

    def set_current(self, frame: FrameData) -> None:
        """Place the current camera at the frame's pose (hidden while the pose is None) with its thumbnail."""
        with self._lock:
            if frame.T_world_cam is None:
                if self._current is not None:
                    self._current.visible = False
                return
            T = np.asarray(frame.T_world_cam, dtype=np.float64).reshape(8)
            p = convert.node_pose(T)
            thumb = None if frame.rgb is None else convert.resize_longest(frame.rgb, self._cfg.thumbnail_side)
            if self._current is None:
                fov, aspect = self._fov_aspect
                if thumb is not None:
                    aspect = thumb.shape[1] / thumb.shape[0]
                self._current = self._server.scene.add_camera_frustum(
                    "/current", fov=fov, aspect=aspect, scale=self._cfg.frustum_scale * 1.5, color=CURRENT_COLOUR,
                    image=thumb, format="jpeg", jpeg_quality=70, thickness=self._cfg.frustum_scale * 0.06,
                    wxyz=p.wxyz, position=p.position)
            else:
                self._current.wxyz, self._current.position = p.wxyz, p.position
                if thumb is not None:
                    self._current.image = thumb
                self._current.visible = True
            self._current_pose = T
            if self._follow:
                self._follow_all()

    def fly_to(self, client: viser.ClientHandle, kf_id: int) -> None:
        """Move one browser's camera to a keyframe's camera (what clicking its frustum does)."""
        with self._lock:
            k = self._kfs.get(kf_id)
            if k is None:
                return
            p = convert.node_pose(k.pose)
        with client.atomic():
            client.camera.wxyz = p.wxyz
            client.camera.position = p.position

    # -------------------------------------------------------------------------------------------------- internal

    def _follow_all(self) -> None:
        """Put every connected browser's camera a little behind and above the current camera, looking along it."""
        p = convert.node_pose(self._current_pose)
        R = convert.rotation_matrix(p.wxyz)
        forward, down = R[:, 2], R[:, 1]
        back = 4.0 * self._cfg.frustum_scale
        eye = p.position - back * forward - 0.5 * back * down
        target = p.position + back * forward
        for client in self._server.get_clients().values():
            with client.atomic():
                client.camera.position = eye
                client.camera.look_at = target
                client.camera.up_direction = -down

    def _colours(self, k: _Keyframe) -> np.ndarray:
        if self._colour_mode == "image":
            return k.rgb
        if k.conf_rgb is None:
            k.conf_rgb = confidence_rgb_full(k.conf)
        return k.conf_rgb

    def _draw_cloud(self, k: _Keyframe, name: str) -> None:
        idx = thinning.select(k.points, k.conf, order=k.order, percentile=self._percentile,
                              voxel=self._voxel / k.pose[7], cap=self._quota)
        if k.shown is not None and np.array_equal(idx, k.shown) and k.cloud is not None:
            return
        k.shown = idx
        pts = k.points[idx] if len(idx) else np.zeros((1, 3), np.float32)
        cols = self._colours(k)[idx] if len(idx) else np.zeros((1, 3), np.uint8)
        if k.cloud is not None and k.cloud.points.shape == pts.shape:
            k.cloud.points = pts
            k.cloud.colors = cols
            return
        if k.cloud is not None:
            k.cloud.remove()
        k.cloud = self._server.scene.add_point_cloud(
            f"{name}/points", pts, cols, point_size=self._point_size, point_shading="flat", precision="float32",
            scale=float(k.pose[7]), visible=len(idx) > 0)

    def _redraw_all(self) -> None:
        for kf_id, k in self._kfs.items():
            self._draw_cloud(k, f"/keyframes/{kf_id}")


def confidence_rgb_full(conf: np.ndarray) -> np.ndarray:
    """Confidence colours ``[N, 3]`` for all of a keyframe's points (missing points, ``conf <= 0``, get black)."""
    out = np.zeros((len(conf), 3), np.uint8)
    ok = np.isfinite(conf) & (conf > 0)
    out[ok] = convert.confidence_colours(conf[ok])
    return out
