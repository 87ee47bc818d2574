"""Browser controls: run commands (pause/resume, tuning on/off), map export as PLY, and display options.

Run commands are not acted on here: they are handed to ``on_command`` (the worker forwards them to the runtime),
so the viewer never blocks the run. Display options act directly on the ``MapScene``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import viser

from viewer import ply
from viewer.config import ViewerConfig
from viewer.scene import MapScene

CommandName = Literal["pause", "resume", "tuning_on", "tuning_off"]


@dataclass(frozen=True)
class Command:
    """A request from a browser to the running system."""

    name: CommandName
    """What to do: ``pause``, ``resume``, ``tuning_on`` or ``tuning_off``."""
    client_id: int = -1
    """The viser client that asked (-1: not from a browser)."""


class Controls:
    """The "Run", "Display" and "Export" folders of the panel."""

    def __init__(self, server: viser.ViserServer, scene: MapScene, *, config: ViewerConfig,
                 on_command: Callable[[Command], None] | None) -> None:
        """Create the controls. With ``on_command=None`` (a finished run) the run controls are disabled."""
        self._server = server
        self._scene = scene
        self._on_command = on_command
        self.paused = False
        gui = server.gui
        live = on_command is not None
        with gui.add_folder("Run", order=0):
            self.pause_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE, disabled=not live,
                                               hint="Pause or resume the run")
            self.tuning_box = gui.add_checkbox("Online tuning", initial_value=True, disabled=not live,
                                               hint="Switch online prompt tuning on or off")
            self.export_button = gui.add_button("Export PLY", icon=viser.Icon.DOWNLOAD,
                                                hint="Download the drawn map as a PLY file")
        with gui.add_folder("Display", order=4):
            self.colour = gui.add_dropdown("Colour", options=("image", "confidence"),
                                           initial_value=config.colour_mode)
            self.percentile = gui.add_slider("Conf. percentile", min=0.0, max=95.0, step=1.0,
                                             initial_value=min(config.conf_percentile, 95.0))
            self.point_size = gui.add_slider("Point size", min=0.001, max=0.05, step=0.001,
                                             initial_value=min(max(config.point_size, 0.001), 0.05))
            self.max_points = gui.add_number("Max points", initial_value=config.max_points, min=1_000,
                                             max=10_000_000, step=1_000)
            self.voxel = gui.add_number("Voxel size", initial_value=config.voxel_size, min=0.0, max=1.0,
                                        step=0.005)
            self.frustums = gui.add_checkbox("Show cameras", initial_value=True)
            self.follow = gui.add_checkbox("Follow camera", initial_value=config.follow_camera)

        self.pause_button.on_click(self._toggle_pause)
        self.tuning_box.on_update(self._toggle_tuning)
        self.export_button.on_click(self._export)
        self.colour.on_update(lambda _: scene.set_colour_mode(self.colour.value))
        self.percentile.on_update(lambda _: scene.set_conf_percentile(float(self.percentile.value)))
        self.point_size.on_update(lambda _: scene.set_point_size(float(self.point_size.value)))
        self.max_points.on_update(lambda _: scene.set_max_points(max(int(self.max_points.value), 1)))
        self.voxel.on_update(lambda _: scene.set_voxel_size(max(float(self.voxel.value), 0.0)))
        self.frustums.on_update(lambda _: scene.set_frustums_visible(bool(self.frustums.value)))
        self.follow.on_update(lambda _: scene.set_follow(bool(self.follow.value)))

    def set_paused(self, paused: bool) -> None:
        """Show the run's real pause state (from the runtime's statistics) on the button."""
        if paused != self.paused:
            self.paused = paused
            self.pause_button.label = "Resume" if paused else "Pause"
            self.pause_button.icon = viser.Icon.PLAYER_PLAY if paused else viser.Icon.PLAYER_PAUSE

    def set_tuning(self, enabled: bool) -> None:
        """Show the run's real tuning state on the checkbox (does not send a command)."""
        if bool(self.tuning_box.value) != enabled:
            self._syncing = True
            try:
                self.tuning_box.value = enabled
            finally:
                self._syncing = False

    _syncing = False

    def _send(self, name: CommandName, client_id: int) -> None:
        if self._on_command is not None:
            self._on_command(Command(name=name, client_id=client_id))

    def _toggle_pause(self, event: viser.GuiEvent) -> None:
        want_pause = not self.paused
        self._send("pause" if want_pause else "resume", event.client_id if event.client else -1)
        self.set_paused(want_pause)  # optimistic; corrected by the next statistics update

    def _toggle_tuning(self, event: viser.GuiEvent) -> None:
        if self._syncing:
            return
        self._send("tuning_on" if self.tuning_box.value else "tuning_off", event.client_id if event.client else -1)

    def export_bytes(self) -> bytes:
        """The drawn map (world frame, image colours) as PLY bytes."""
        pts, cols = self._scene.world_points()
        return ply.ply_bytes(pts, cols)

    def _export(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        data = self.export_bytes()
        event.client.send_file_download("online3r_map.ply", data, save_immediately=True)
