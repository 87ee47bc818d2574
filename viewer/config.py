"""Typed configuration of the browser viewer (tyro turns it into ``online3r-view`` / ``online3r-app`` options)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from viewer.errors import ViewerError


@dataclass
class ViewerConfig:
    """Options of the viser viewer: where it listens and how much it draws (the run's ``viewer`` section)."""

    enabled: bool = True
    """Start the viewer with the run (``--no-viewer`` to run headless); ``online3r-view`` ignores it."""
    host: str = "127.0.0.1"
    """Address to listen on. Keep 127.0.0.1 and use SSH port forwarding to reach it from another machine; pass
    0.0.0.0 only on a trusted network."""
    port: int = 8080
    """TCP port of the web page (0 = any free port; a busy port is moved to the next free one)."""
    max_points: int = 600_000
    """Cap on the number of map points shown in the browser, all keyframes together. Keyframe clouds are thinned
    (by random subsets nested in each other) so that the total stays under this."""
    voxel_size: float = 0.0
    """Voxel edge in world units for thinning each keyframe cloud (0 = no voxel thinning, only the cap)."""
    point_size: float = 0.01
    """Size of a drawn point, in world units."""
    conf_percentile: float = 20.0
    """Hide the lowest this-many percent of each keyframe's points by confidence (0..100)."""
    colour_mode: Literal["image", "confidence"] = "image"
    """Colour the points by the keyframe image or by confidence (a blue-to-yellow ramp)."""
    frustum_scale: float = 0.08
    """Size of the drawn camera frustums, in world units."""
    thumbnail_side: int = 96
    """Longest side in pixels of the keyframe thumbnails drawn in the frustums."""
    panel_image_side: int = 256
    """Longest side in pixels of the current-frame and last-keyframe images in the panel."""
    follow_camera: bool = False
    """Start with the browser camera following the current camera."""
    max_update_hz: float = 10.0
    """At most this many scene refreshes per second; newer state replaces older state that was not drawn yet."""
    wait_for_browser_s: float = 0.0
    """When > 0 the app holds the run's start until a browser connects (at most this long); the viewer then asks
    for the start (``Control(paused=False)``) as soon as the first browser has the page open."""
    keep: bool | None = None
    """After the run (outputs written, summary printed) keep serving its final map until Ctrl-C (read by the app,
    which serves the run's outputs as ``online3r-view OUTDIR`` does, on the live viewer's port): true, false, or
    null = when someone may be watching, i.e. stdin and stdout are terminals (``--viewer-keep`` /
    ``--no-viewer-keep``). Never without the viewer, nor after a failed or interrupted run; ``online3r-view``
    ignores it."""
    nice: int = 10
    """Niceness added to the viewer process (0..19): the OS then gives the tracker the CPU first, so the viewer
    cannot slow it down even on a machine with few cores."""
    seed: int = 0
    """Seed of the per-keyframe random order used to thin clouds (the view is reproducible)."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> ViewerConfig:
        """Return self, or raise ``ViewerError`` naming the first bad option."""
        if not 0 <= self.port <= 65535:
            raise ViewerError(f"viewer port must be in 0..65535, got {self.port}")
        if self.max_points < 1:
            raise ViewerError(f"max_points must be at least 1, got {self.max_points}")
        if self.voxel_size < 0:
            raise ViewerError(f"voxel_size must be >= 0 (0 disables voxel thinning), got {self.voxel_size}")
        if self.point_size <= 0:
            raise ViewerError(f"point_size must be > 0, got {self.point_size}")
        if not 0.0 <= self.conf_percentile < 100.0:
            raise ViewerError(f"conf_percentile must be in [0, 100), got {self.conf_percentile}")
        if self.colour_mode not in ("image", "confidence"):
            raise ViewerError(f"colour_mode must be 'image' or 'confidence', got {self.colour_mode!r}")
        if self.thumbnail_side < 8 or self.panel_image_side < 8:
            raise ViewerError("thumbnail_side and panel_image_side must be at least 8 pixels")
        if not 0 <= self.nice <= 19:
            raise ViewerError(f"nice must be in 0..19, got {self.nice}")
        if not self.wait_for_browser_s >= 0:
            raise ViewerError(f"wait_for_browser_s must be >= 0, got {self.wait_for_browser_s}")
        if self.max_update_hz <= 0:
            raise ViewerError(f"max_update_hz must be > 0, got {self.max_update_hz}")
        return self
