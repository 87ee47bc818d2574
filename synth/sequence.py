"""Generate a whole synthetic sequence: scene + camera path + rendering + writing (what ``online3r-synth`` runs)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.families import get_family
from synth.paths import PathOptions, camera_path
from synth.render import default_intrinsics, render, torch_threads
from synth.scene import build_scene
from synth.writer import SequenceWriter, WriteOptions


@dataclass(frozen=True)
class SynthConfig:
    """Options of one synthetic sequence."""

    out: Path
    """Output folder (created; existing files with the same names are overwritten)."""
    seed: int = 0
    """Scene and path seed: the same seed and family give the same sequence."""
    frames: int = 300
    """Number of frames."""
    family: str = "apartment"
    """Scene family (see synth.families.FAMILIES)."""
    width: int = 224
    """Image width, pixels."""
    height: int = 160
    """Image height, pixels."""
    fps: float = 30.0
    """Frame rate of the timestamps and the video."""
    loop: bool | None = None
    """Close a loop back to the start (None: decided by the seed)."""
    hfov_deg: float = 65.0
    """Horizontal field of view, degrees."""
    noise: float = 0.0
    """Std of Gaussian colour noise in [0, 1] units (0 = none)."""
    video: bool = True
    """Also write video.mp4."""
    point_cloud: bool = True
    """Also write gt.ply."""
    batch: int = 8
    """Frames rendered per ray-casting batch."""
    threads: int = 1
    """torch intra-op threads for rendering (1 is fastest on a busy 2-core machine; frame files are encoded on a
    second thread)."""

    def validate(self) -> None:
        """Raise ``ValueError`` with a clear message for bad values."""
        get_family(self.family)
        if self.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {self.frames}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ValueError(f"--width/--height must be within 16..4096, got {self.width}x{self.height}")
        if not self.fps > 0:
            raise ValueError(f"--fps must be > 0, got {self.fps}")
        if not 10 <= self.hfov_deg <= 150:
            raise ValueError(f"--hfov-deg must be within 10..150, got {self.hfov_deg}")
        if self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        if self.noise < 0:
            raise ValueError(f"--noise must be >= 0, got {self.noise}")


@dataclass(frozen=True)
class SynthResult:
    """What :func:`generate_sequence` did."""

    out: Path
    """Folder written."""
    frames: int
    """Frames written."""
    seconds: float
    """Wall time of the whole generation."""
    render_seconds: float
    """Of which ray casting and shading."""
    cpu_seconds: float
    """Process CPU time of the generation (all threads); below ``seconds`` when the machine is busy."""


def generate_sequence(config: SynthConfig) -> SynthResult:
    """Render and write one sequence (TUM layout + mp4 + gt.ply, see :mod:`synth.writer`)."""
    config.validate()
    with torch_threads(config.threads):
        return _generate(config)


def _generate(config: SynthConfig) -> SynthResult:
    t0 = time.perf_counter()
    c0 = time.process_time()
    scene = build_scene(seed=config.seed, family=config.family)
    poses = camera_path(scene, seed=config.seed, options=PathOptions(n_frames=config.frames, fps=config.fps,
                                                                     loop=config.loop))
    K = default_intrinsics(config.width, config.height, hfov_deg=config.hfov_deg)
    meta = {"generator": "online3r-synth", "seed": config.seed, "family": config.family,
            "held_out_family": get_family(config.family).held_out, "loop_closed": poses_close_loop(poses),
            "noise": config.noise, "hfov_deg": config.hfov_deg}
    t_render = 0.0
    with SequenceWriter(config.out, intrinsics=K, fps=config.fps, meta=meta,
                        options=WriteOptions(video=config.video, point_cloud=config.point_cloud)) as w:
        for b0 in range(0, len(poses), config.batch):
            tr = time.perf_counter()
            out = render(scene, T_world_cam=poses[b0:b0 + config.batch], intrinsics=K, noise=config.noise,
                         noise_seed=config.seed * 100003 + b0)
            t_render += time.perf_counter() - tr
            for k in range(len(out.rgb)):
                w.add(out.rgb[k], out.depth[k], poses[b0 + k])
    return SynthResult(out=Path(config.out), frames=int(len(poses)), seconds=time.perf_counter() - t0,
                       render_seconds=t_render, cpu_seconds=time.process_time() - c0)


def poses_close_loop(poses: np.ndarray, *, tol_m: float = 0.2) -> bool:
    """Whether the last pose is within ``tol_m`` of the first (a closed loop)."""
    return bool(np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]) < tol_m)
