"""The viewer as one object: a viser server with the map scene, the panels and the controls.

``Viewer`` owns the web server (its own threads; nothing here blocks a caller for long) and exposes plain methods
that the live worker and ``online3r-view`` call. Browsers may come and go: all state is sent through viser's
server-wide API, which keeps it and replays it to every browser that connects later.
"""

from __future__ import annotations

import contextlib
import io
import logging
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import viser

from viewer.config import ViewerConfig
from viewer.controls import Command, Controls
from viewer.errors import ViewerError
from viewer.export_panel import ExportPanel
from viewer.panels import Panels
from viewer.scene import MapScene
from viewer.state import FrameData, KeyframeData, RunStats, TuningSample

log = logging.getLogger(__name__)


def display_host(host: str) -> str:
    """The host to put in a URL for a server bound to ``host`` (all-interfaces binds are reached locally)."""
    return "127.0.0.1" if host in ("0.0.0.0", "", "*") else ("[::1]" if host == "::" else host)


class Viewer:
    """A running browser viewer. Use as a context manager, or call :meth:`close`."""

    def __init__(self, *, config: ViewerConfig, on_command: Callable[[Command], None] | None = None,
                 title: str = "Online3R", run_dir: Path | None = None) -> None:
        """Start serving on ``config.host:config.port`` (port 0 = any free port).

        ``on_command`` receives pause/resume and tuning on/off requests from browsers; None (a finished run)
        disables those controls. ``run_dir`` is the run's output folder, which the panel's export button writes
        next to (None: no export). Raises ``ViewerError`` if the port cannot be bound.
        """
        self.config = config.validate()
        # viser prints a banner on stdout even with verbose=False; we print our own one-line URL instead.
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server = viser.ViserServer(host=config.host, port=config.port, label=title, verbose=False)
        except OSError as e:
            raise ViewerError(f"cannot serve the viewer on {config.host}:{config.port}: {e.strerror or e}; "
                              "choose another port") from e
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.server.scene.set_up_direction("-y")  # OpenCV cameras: the first camera's -y is up
        self.server.scene.world_axes.visible = False
        self.scene = MapScene(self.server, config=config)
        self.controls = Controls(self.server, self.scene, config=config, on_command=on_command)
        self.panels = Panels(self.server, config=config)
        self.export_panel = ExportPanel(self.server, run_dir=run_dir)
        self._trajectory: list[np.ndarray] = []
        self._last_traj_index = -1
        self._framed = False
        # Until a map exists: look from behind and above the first camera (the world origin) along +z.
        self.set_initial_view(eye=np.array([0.0, -1.0, -2.0]), target=np.array([0.0, 0.0, 1.5]), move_clients=False)

    # --------------------------------------------------------------------------------------------- facts

    @property
    def port(self) -> int:
        """The TCP port actually serving (differs from the config when it was 0 or busy)."""
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        """Address to open in a browser on this machine."""
        return f"http://{display_host(self.config.host)}:{self.port}/"

    def n_clients(self) -> int:
        """Browsers connected right now."""
        return len(self.server.get_clients())

    # --------------------------------------------------------------------------------------------- view

    def set_initial_view(self, *, eye: np.ndarray, target: np.ndarray, move_clients: bool = False) -> None:
        """Where new browsers (and "reset view") start: camera at world point ``eye`` looking at ``target``.

        With ``move_clients`` the browsers already connected are moved there too.
        """
        eye = np.asarray(eye, np.float64).reshape(3)
        target = np.asarray(target, np.float64).reshape(3)
        if not (np.all(np.isfinite(eye)) and np.all(np.isfinite(target))) or np.allclose(eye, target):
            raise ViewerError("the initial view needs finite, distinct eye and target points")
        self.server.initial_camera.position = tuple(eye)
        self.server.initial_camera.look_at = tuple(target)
        self.server.initial_camera.up = (0.0, -1.0, 0.0)
        if move_clients:
            for client in self.server.get_clients().values():
                with client.atomic():
                    client.camera.position = eye
                    client.camera.look_at = target
                    client.camera.up_direction = (0.0, -1.0, 0.0)

    def frame_map(self, *, move_clients: bool = False) -> bool:
        """Point the initial view at the drawn map (from behind and above its cameras); False if there is none."""
        pts = self.scene.world_sample(50_000)
        if len(pts) == 0:
            return False
        centres = np.stack([self.scene.keyframe_pose(i)[:3] for i in self.scene.keyframe_ids])
        target = np.median(pts, axis=0).astype(np.float64)
        lo, hi = np.percentile(pts, [5, 95], axis=0)
        extent = float(np.linalg.norm(hi - lo))
        view_dir = target - centres.mean(axis=0)
        if np.linalg.norm(view_dir) < 1e-6:
            view_dir = np.array([0.0, 0.0, 1.0])
        view_dir /= np.linalg.norm(view_dir)
        eye = target - view_dir * extent * 0.9 + np.array([0.0, -0.45 * extent, 0.0])
        # look a little to the right of the map so that the side panel does not cover it
        right = np.cross([0.0, 1.0, 0.0], view_dir)
        if np.linalg.norm(right) > 1e-6:
            shift = right / np.linalg.norm(right) * 0.2 * extent
            eye, target = eye + shift, target + shift
        self.set_initial_view(eye=eye, target=target, move_clients=move_clients)
        self._framed = True
        return True

    # --------------------------------------------------------------------------------------------- updates

    def add_keyframe(self, kf: KeyframeData) -> None:
        """Add (or replace) a keyframe cloud and show its image as the last keyframe."""
        self.scene.set_keyframe(kf)
        if kf.kf_id >= max(self.scene.keyframe_ids, default=-1):
            self.panels.set_keyframe_image(np.asarray(kf.rgb))

    def set_poses(self, poses: Mapping[int, np.ndarray]) -> int:
        """Move keyframes after a backend solve (``{kf_id: T_world_cam [8]}``); returns how many moved."""
        return self.scene.set_poses(poses)

    def set_frame(self, frame: FrameData) -> None:
        """Show the newest frame: current camera, trajectory point and panel image."""
        if frame.rgb is not None:
            self.panels.set_current_image(frame.rgb)
        self.scene.set_current(frame)
        if frame.T_world_cam is not None and frame.index > self._last_traj_index:
            self._last_traj_index = frame.index
            self._trajectory.append(np.asarray(frame.T_world_cam, np.float64).reshape(8)[:3].copy())
            self.scene.set_trajectory(np.stack(self._trajectory))

    def set_trajectory(self, positions: np.ndarray) -> None:
        """Replace the drawn camera path with world positions ``[N, 3]`` (e.g. all frames after a solve)."""
        pts = np.asarray(positions, np.float64).reshape(-1, 3)
        self._trajectory = list(pts)
        self.scene.set_trajectory(pts)

    def set_stats(self, stats: RunStats) -> None:
        """Update the statistics table and the run controls' state."""
        self.panels.set_stats(stats)
        self.controls.set_paused(stats.paused)
        self.controls.set_tuning(stats.tuning_enabled)

    def add_tuning(self, sample: TuningSample) -> None:
        """Append a tuning step to the loss plot."""
        self.panels.add_tuning(sample)

    def flush(self) -> None:
        """Push queued messages to the browsers now."""
        self.server.flush()

    def close(self) -> None:
        """Stop the web server (browsers show "disconnected")."""
        with contextlib.suppress(Exception):
            self.server.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
