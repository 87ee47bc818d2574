"""What the viewer draws, as plain data: keyframes, the current frame, run statistics and tuning losses.

The worker turns the runtime's messages into these; ``online3r-view`` builds them from a finished run's files.
Poses are Sim(3) ``[8]`` arrays ``[tx, ty, tz, qx, qy, qz, qw, s]``, ``T_world_cam``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from viewer.errors import ViewerError


@dataclass
class KeyframeData:
    """One keyframe: its pointmap in its own camera frame, confidences, image and pose."""

    kf_id: int
    """Keyframe id (stable over the run; the backend refers to keyframes by it)."""
    T_world_cam: np.ndarray
    """Sim(3) pose ``[8]`` of the keyframe camera in the world."""
    points_cam: np.ndarray
    """Pointmap ``[H, W, 3]`` float32 in the keyframe's camera frame (OpenCV axes, model units)."""
    conf: np.ndarray
    """Confidence ``[H, W]`` float32 (``>= 1`` for MASt3R; ``0`` marks a missing point)."""
    rgb: np.ndarray
    """Image ``uint8 [H, W, 3]`` matching the pointmap pixel for pixel."""
    frame_index: int = -1
    """Index of the video frame this keyframe was made from (-1 unknown)."""
    fy: float | None = None
    """Vertical focal length in pixels of the ``H``-row image, for the frustum's field of view (None: estimated
    from the pointmap)."""

    def validate(self) -> KeyframeData:
        """Return self, or raise ``ViewerError`` saying which array has the wrong shape or type."""
        p = np.asarray(self.points_cam)
        if p.ndim != 3 or p.shape[2] != 3:
            raise ViewerError(f"keyframe {self.kf_id}: points_cam must be [H, W, 3], got {p.shape}")
        h, w = p.shape[:2]
        if np.asarray(self.conf).shape != (h, w):
            raise ViewerError(f"keyframe {self.kf_id}: conf must be [{h}, {w}], got {np.asarray(self.conf).shape}")
        rgb = np.asarray(self.rgb)
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ViewerError(f"keyframe {self.kf_id}: rgb must be uint8 [{h}, {w}, 3], got {rgb.dtype} {rgb.shape}")
        if np.asarray(self.T_world_cam).reshape(-1).shape != (8,):
            raise ViewerError(f"keyframe {self.kf_id}: T_world_cam must be a Sim(3) [8] array")
        return self


@dataclass
class FrameData:
    """The newest tracked frame."""

    index: int
    """Frame index in the video."""
    T_world_cam: np.ndarray | None = None
    """Sim(3) pose ``[8]`` (None while not tracked, e.g. lost)."""
    rgb: np.ndarray | None = None
    """Image ``uint8 [H, W, 3]``, or None when the runtime did not send it."""
    timestamp: float = 0.0
    """Timestamp in seconds."""


@dataclass
class RunStats:
    """Live statistics shown in the panel."""

    fps: float = 0.0
    """Tracked frames per second (recent average)."""
    frames: int = 0
    """Frames tracked so far."""
    keyframes: int = 0
    """Keyframes in the map."""
    backend_iterations: int = 0
    """Gauss-Newton iterations the backend has run."""
    relocalisations: int = 0
    """Successful relocalisations."""
    prompt_version: int = 0
    """Version of the visual prompt the tracker uses (0 = untuned)."""
    tuning_enabled: bool = True
    """Whether online tuning is on."""
    paused: bool = False
    """Whether the run is paused."""
    status: str = ""
    """A short status word from the runtime (e.g. "tracking", "lost", "finished")."""


@dataclass
class TuningSample:
    """Loss terms of one tuning step, plotted against the keyframe count."""

    keyframe: int
    """Keyframe count (x axis) when the step ran."""
    terms: dict[str, float] = field(default_factory=dict)
    """Loss name to value, e.g. ``{"local": 0.31, "global": 0.12}``."""
    prompt_version: int = 0
    """Prompt version produced by the step."""
