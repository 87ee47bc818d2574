"""Procedural indoor scenes with exact ground truth for training and testing.

On-the-fly API (for the demo-network trainer)::

    from synth import build_scene, camera_path, render, default_intrinsics, PathOptions
    scene = build_scene(seed=7, family="office")            # deterministic per (seed, family)
    K = default_intrinsics(224, 160)                         # geometry.camera.Intrinsics
    poses = camera_path(scene, seed=7, options=PathOptions(n_frames=100))   # T_world_cam [N, 4, 4]
    out = render(scene, T_world_cam=poses[:8], intrinsics=K)  # out.rgb uint8 [8, H, W, 3], out.depth float32 metres

Families: ``synth.families.TRAIN_FAMILIES`` / ``HELD_OUT_FAMILIES``. Files: ``online3r-synth`` (``synth.cli``).
"""

from synth.families import FAMILIES, HELD_OUT_FAMILIES, TRAIN_FAMILIES, get_family
from synth.paths import PathOptions, camera_path, look_at
from synth.render import RenderOutput, default_intrinsics, render
from synth.scene import Scene, build_scene

__all__ = ["FAMILIES", "HELD_OUT_FAMILIES", "TRAIN_FAMILIES", "PathOptions", "RenderOutput", "Scene", "build_scene",
           "camera_path", "default_intrinsics", "get_family", "look_at", "render"]
