"""Synthetic sequences for the backend's end-to-end tests: the frontend tracker + oracle predictor + backend.

A camera looks down (+z) at the frontend's analytic height field and flies a closed circle, so the end of the
sequence revisits the start. ``cut`` frames carry no depth (the oracle then predicts nothing usable: tracking is
lost and relocalisation must fail on them) while the camera keeps moving.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from backend.backend import Backend
from backend.config import BackendConfig
from frontend.keyframes import Frame, KeyframeStore
from frontend.predictor import OracleConfig, OraclePredictor
from frontend.synthetic import default_intrinsics, render_depth
from frontend.tracker import Tracker
from geometry import sim3
from geometry.align import alignment_residuals, umeyama


def circle_poses(n: int, *, radius: float = 1.6, turns: float = 1.0) -> torch.Tensor:
    """``[n, 8]`` ``T_world_cam`` on a circle in the z = 0 plane, looking at +z, slowly yawing."""
    out = []
    for k in range(n):
        a = 2 * math.pi * turns * k / n
        xi = torch.tensor([0, 0, 0, 0, 0, 0.3 * math.sin(a), 0], dtype=torch.float64)
        T = sim3.exp(xi)
        T[0], T[1] = radius * math.cos(a) - radius, radius * math.sin(a)
        out.append(T)
    return torch.stack(out)


def make_frames(poses: torch.Tensor, *, width: int = 48, height: int = 36, cut: range | None = None) -> list[Frame]:
    """Frames with rendered depth and ground truth; frames in ``cut`` have black images and no depth."""
    K = default_intrinsics(width, height)
    frames = []
    for k, T in enumerate(poses):
        depth = render_depth(K, T).reshape(height, width).float()
        rgb = (torch.rand(height, width, 3, generator=torch.Generator().manual_seed(k)) * 255).to(torch.uint8)
        if cut is not None and k in cut:
            depth = torch.zeros_like(depth)
            rgb = torch.zeros_like(rgb)
        frames.append(Frame(frame_id=k, timestamp=float(k), rgb=rgb, depth=depth, T_WC_gt=T))
    return frames


class DriftingOracle:
    """The oracle with a systematic scale drift: every prediction involving frame ``f`` as view 1 is scaled by
    ``exp(rate · f)`` (both views of a pair share the scale, as MASt3R's do), so tracked scale drifts steadily."""

    def __init__(self, inner: OraclePredictor, *, rate: float) -> None:
        self.inner = inner
        self.rate = rate

    def _s(self, view) -> float:
        return math.exp(self.rate * view.frame_id)

    def mono(self, view):
        p = self.inner.mono(view)
        p.X = p.X * self._s(view)
        return p

    def pair(self, view1, view2):
        p1, p2 = self.inner.pair(view1, view2)
        s = self._s(view1)
        p1.X, p2.X = p1.X * s, p2.X * s
        return p1, p2


class OracleTokens:
    """Retrieval features for oracle runs: smooth random Fourier features (wavelength ``wavelength`` m) of the true
    world points, per pixel, averaged over 16x16 cells. A place-recognition oracle, like the predictor itself."""

    def __init__(self, K, *, wavelength: float = 3.0, dim: int = 64) -> None:
        self.K = K
        self.wavelength = wavelength
        self.dim = dim

    def tokens(self, view) -> torch.Tensor:
        from frontend.synthetic import fourier_descriptors
        from geometry.rays import backproject_depth

        d = view.depth.double()
        has = d > 0
        if not bool(has.any()):
            return torch.zeros(1, self.dim)
        d = torch.where(has, d, d[has].median())
        world = sim3.act(view.T_WC_gt, backproject_depth(d, self.K))
        f = fourier_descriptors(world, dim=self.dim, wavelength=self.wavelength, seed=1).float()
        H, W = view.shape
        h, w = H // 16, W // 16
        return f.reshape(H, W, -1)[: 16 * h, : 16 * w].reshape(h, 16, w, 16, -1).mean((1, 3)).reshape(h * w, -1)


@dataclass
class RunResult:
    """Outcome of one run."""

    frame_ids: list[int]
    """Frames with a pose (lost frames are left out)."""
    poses: torch.Tensor
    """``[n, 8]`` all-frame ``T_world_cam`` from the final keyframe poses."""
    ate: float
    """RMSE (m) of the camera centres after Sim(3) alignment to the ground truth."""
    backend: Backend | None
    """The backend (None when off)."""
    tracker: Tracker
    """The tracker."""
    n_lost: int
    """Frames processed while lost."""


def ate(est: torch.Tensor, gt: torch.Tensor) -> float:
    """Sim(3)-aligned RMSE of camera centres ``[n, 8]`` (translation parts)."""
    R, t, s = umeyama(est[:, :3], gt[:, :3], with_scale=True)
    res = alignment_residuals(est[:, :3], gt[:, :3], R, t, s)
    return float(res.pow(2).mean().sqrt())


def run(frames: list[Frame], *, backend_on: bool, oracle: OracleConfig, config: BackendConfig | None = None,
        drift: float = 0.0) -> RunResult:
    """Track ``frames`` with the oracle; with ``backend_on`` every new keyframe is joined and optimised (blocking,
    like MASt3R-SLAM's single-thread mode) and lost frames are relocalised."""
    H, W = frames[0].shape
    K = default_intrinsics(W, H)
    pred = OraclePredictor(K, config=oracle)
    if drift:
        pred = DriftingOracle(pred, rate=drift)
    store = KeyframeStore()
    tracker = Tracker(pred, keyframes=store, intrinsics=K)
    be = Backend(predictor=pred, keyframes=store, config=config, tokens=OracleTokens(K)) if backend_on else None
    n_lost = 0
    for f in frames:
        res = tracker.step(f)
        if be is None:
            n_lost += int(res.lost)
            continue
        if res.new_keyframe:
            be.step_keyframe(res.kf_index)
        if res.lost:
            n_lost += 1
            cand = tracker.reloc_candidate()
            if cand is not None:
                out = be.relocalise(*cand)
                if out.success:
                    tracker.relocalized(out.kf_id)
    ids, _, T = tracker.trajectory()
    gt = torch.stack([frames[i].T_WC_gt for i in ids])
    return RunResult(frame_ids=ids, poses=T, ate=ate(T, gt), backend=be, tracker=tracker, n_lost=n_lost)
