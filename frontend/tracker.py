"""The per-frame frontend component: track each frame against the last keyframe, fuse, decide keyframes.

One call of :meth:`Tracker.step` per frame (mast3r_slam.md §1 main loop, §6):

* first frame (INIT): a mono prediction becomes keyframe 0 at the identity pose;
* TRACKING: asymmetric prediction (view 1 = frame, view 2 = keyframe), dense matching with the previous match as
  warm start, relative Sim(3) by Gauss-Newton, fusion of the pair's keyframe points into the keyframe, and the
  keyframe rule ``min(match_frac, unique_frac) < match_frac_thresh`` (the current frame becomes the new keyframe and
  the warm start is reset);
* a failed track (too few matches, singular system) switches to RELOC: later frames get a mono prediction and are
  offered for relocalisation (:meth:`Tracker.reloc_candidate`) until :meth:`Tracker.relocalized` is called.

Every frame's pose is stored **relative to its keyframe** (``T_kf_frame``), so :meth:`Tracker.trajectory` rebuilds
all-frame poses from the current keyframe poses after the backend has moved them. The component has plain step
methods and no threads, so the same object runs inside a process loop or deterministically in one process.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch

from frontend.config import FrontendConfig
from frontend.errors import FrontendError
from frontend.fusion import MapState, fuse, init_map
from frontend.keyframes import Frame, Keyframe, KeyframeStore, KeyframeStoreLike
from frontend.matching import match, match_quality
from frontend.predictor import Prediction, Predictor
from frontend.tracking import GNResult, TrackStatus, optimize_sim3, subsample_mask
from geometry import sim3
from geometry.camera import Intrinsics
from geometry.rays import constrain_to_rays

__all__ = ["FrameResult", "FrameTrack", "Tracker", "TrackerMode"]


class TrackerMode(enum.Enum):
    """State of the tracker."""

    INIT = "init"
    """No keyframe yet."""
    TRACKING = "tracking"
    """Tracking against the last keyframe."""
    RELOC = "reloc"
    """Lost: waiting for a relocalisation."""


@dataclass
class FrameTrack:
    """What is remembered of every processed frame (enough to rebuild its world pose)."""

    frame_id: int
    """Frame index in the stream."""
    timestamp: float
    """Frame timestamp."""
    kf_index: int
    """Keyframe the pose is expressed against (-1 for a frame processed while lost)."""
    T_kf_frame: torch.Tensor
    """``float64 [8]`` pose of the frame in its keyframe's camera frame (identity for keyframes themselves)."""


@dataclass
class FrameResult:
    """Outcome of :meth:`Tracker.step` for one frame."""

    frame_id: int
    """Frame index in the stream."""
    mode: TrackerMode
    """Tracker mode after this frame."""
    T_WC: torch.Tensor
    """``float64 [8]`` world pose estimate (the initial guess if the frame was lost)."""
    kf_index: int
    """Keyframe the frame's pose is stored against (the new keyframe itself when one was made; -1 when lost)."""
    new_keyframe: bool
    """True if this frame became a keyframe (always for the first frame)."""
    lost: bool
    """True if tracking failed (or the tracker was already lost): relocalisation is needed."""
    status: TrackStatus | None
    """Gauss-Newton outcome (None for INIT / RELOC frames)."""
    gn: GNResult | None
    """Gauss-Newton details (None for INIT / RELOC frames)."""
    match_frac: float
    """Fraction of keyframe pixels with a valid match of quality above Q_conf."""
    unique_frac: float
    """Fraction of frame pixels that are the match of at least one valid keyframe pixel."""
    X: torch.Tensor
    """``float32 [H*W, 3]`` the frame's own pointmap (frame coordinates), for display."""
    C: torch.Tensor
    """``float32 [H*W]`` its confidence."""


def _flat(p: Prediction, H: int, W: int) -> Prediction:
    n = H * W
    if p.X.shape != (n, 3) or p.C.shape != (n,) or p.Q.shape != (n,):
        raise FrontendError(f"predictor output has X {tuple(p.X.shape)}, C {tuple(p.C.shape)}, Q {tuple(p.Q.shape)}; "
                            f"expected [{n}, 3], [{n}], [{n}] for {W}x{H} frames")
    return p


class Tracker:
    """Frontend tracker component (see module docstring)."""

    def __init__(self, predictor: Predictor, *, config: FrontendConfig | None = None,
                 keyframes: KeyframeStoreLike | None = None, intrinsics: Intrinsics | None = None) -> None:
        self.predictor = predictor
        self.config = config or FrontendConfig()
        self.keyframes: KeyframeStoreLike = keyframes if keyframes is not None else KeyframeStore()
        if self.config.use_calib and intrinsics is None:
            raise FrontendError("calibrated tracking (use_calib) needs the working-resolution intrinsics; pass "
                                "intrinsics= or switch use_calib off")
        self.K = intrinsics
        self.mode = TrackerMode.INIT
        self.tracks: list[FrameTrack] = []
        """One entry per processed frame, in order."""
        self._warm: torch.Tensor | None = None
        self._last: FrameTrack | None = None
        self._reloc: tuple[Frame, MapState] | None = None
        self._sample: torch.Tensor | None = None

    # ------------------------------------------------------------------ public API
    def step(self, frame: Frame) -> FrameResult:
        """Process one frame (see module docstring)."""
        if self.K is not None and frame.shape != (self.K.height, self.K.width):
            raise FrontendError(f"frame {frame.frame_id} is {frame.shape[1]}x{frame.shape[0]} but the intrinsics are "
                                f"for {self.K.width}x{self.K.height}")
        if self.mode is TrackerMode.INIT:
            return self._init(frame)
        if self.mode is TrackerMode.RELOC:
            return self._lost(frame)
        return self._track(frame)

    def relocalized(self, kf_index: int) -> None:
        """The backend relocalised the last lost frame as keyframe ``kf_index``: resume tracking against it."""
        kf = self.keyframes[kf_index]
        self.mode = TrackerMode.TRACKING
        self._warm = None
        self._reloc = None
        self._last = FrameTrack(kf.frame_id, kf.timestamp, kf_index, sim3.identity(dtype=torch.float64))
        for t in reversed(self.tracks):
            if t.frame_id == kf.frame_id:
                t.kf_index, t.T_kf_frame = kf_index, sim3.identity(dtype=torch.float64)
                break

    def reloc_candidate(self) -> tuple[Frame, MapState] | None:
        """The latest lost frame and its mono pointmap (to offer to relocalisation), or None when not lost."""
        return self._reloc

    def trajectory(self) -> tuple[list[int], list[float], torch.Tensor]:
        """All tracked frames' ``(frame_ids, timestamps, T_world_cam [n, 8])`` from the current keyframe poses.

        Frames processed while lost (no keyframe) are left out.
        """
        ids, ts, poses = [], [], []
        kf_poses = self.keyframes.poses()
        for t in self.tracks:
            if t.kf_index < 0:
                continue
            ids.append(t.frame_id)
            ts.append(t.timestamp)
            poses.append(sim3.compose(kf_poses[t.kf_index], t.T_kf_frame))
        T = torch.stack(poses) if poses else sim3.identity(0, dtype=torch.float64)
        return ids, ts, T

    # ------------------------------------------------------------------ steps
    def _new_keyframe(self, frame: Frame, T_WC: torch.Tensor, state: MapState) -> int:
        idx = self.keyframes.append(Keyframe.from_frame(frame, T_WC=T_WC, state=state))
        self._warm = None
        return idx

    def _record(self, frame: Frame, kf_index: int, T_kf_frame: torch.Tensor) -> None:
        t = FrameTrack(frame.frame_id, frame.timestamp, kf_index, T_kf_frame.to(torch.float64).clone())
        self.tracks.append(t)
        if kf_index >= 0:
            self._last = t

    def _init(self, frame: Frame) -> FrameResult:
        p = _flat(self.predictor.mono(frame), *frame.shape)
        state = init_map(p.X, p.C, score=self.config.tracking.filtering_score)
        T = sim3.identity(dtype=torch.float64)
        idx = self._new_keyframe(frame, T, state)
        self._record(frame, idx, sim3.identity(dtype=torch.float64))
        self.mode = TrackerMode.TRACKING
        return FrameResult(frame.frame_id, self.mode, T, idx, True, False, None, None, 1.0, 1.0, p.X, p.C)

    def _guess(self) -> tuple[int, torch.Tensor]:
        """Index of the last keyframe and the initial guess of ``T_kf_frame`` (the previous frame's pose)."""
        k = len(self.keyframes) - 1
        kf_T = self.keyframes[k].T_WC
        if self._last is None:
            return k, sim3.identity(dtype=torch.float64)
        prev_world = sim3.compose(self.keyframes[self._last.kf_index].T_WC, self._last.T_kf_frame)
        return k, sim3.relative(kf_T, prev_world)

    def _lost(self, frame: Frame) -> FrameResult:
        p = _flat(self.predictor.mono(frame), *frame.shape)
        self._reloc = (frame, init_map(p.X, p.C, score=self.config.tracking.filtering_score))
        self._record(frame, -1, sim3.identity(dtype=torch.float64))
        T = self._world_guess()
        return FrameResult(frame.frame_id, self.mode, T, -1, False, True, None, None, 0.0, 0.0, p.X, p.C)

    def _world_guess(self) -> torch.Tensor:
        if self._last is None:
            return sim3.identity(dtype=torch.float64)
        return sim3.compose(self.keyframes[self._last.kf_index].T_WC, self._last.T_kf_frame)

    def _track(self, frame: Frame) -> FrameResult:
        cfg, tcfg = self.config, self.config.tracking
        H, W = frame.shape
        k, T_init = self._guess()
        kf = self.keyframes[k]
        if kf.shape != frame.shape:
            raise FrontendError(f"frame {frame.frame_id} is {W}x{H} but keyframe {k} is {kf.shape[1]}x{kf.shape[0]}")
        pf, pk = self.predictor.pair(frame, kf)
        pf, pk = _flat(pf, H, W), _flat(pk, H, W)
        D11 = pf.D.reshape(1, H, W, -1) if pf.D is not None else None
        D21 = pk.D.reshape(1, H, W, -1) if pk.D is not None else None
        m = match(pf.X.reshape(1, H, W, 3), pk.X.reshape(1, H, W, 3), D11, D21,
                  idx_init=None if self._warm is None else self._warm[None], config=cfg.matching)
        idx, valid_match = m.idx[0], m.valid[0]
        self._warm = idx
        Qk = match_quality(pf.Q[None], pk.Q[None], idx[None])[0]
        frame_state = init_map(pf.X, pf.C, score=tcfg.filtering_score)
        Xf_map, Xk_map = frame_state.X, kf.X
        if cfg.use_calib:
            assert self.K is not None
            Xf_map, Xk_map = constrain_to_rays(Xf_map, self.K), constrain_to_rays(Xk_map, self.K)
        Xf = Xf_map[idx]
        Cf = frame_state.average_conf()[idx]
        Ck = kf.average_conf()
        valid_opt = valid_match & (Cf > tcfg.C_conf) & (Ck > tcfg.C_conf) & (Qk > tcfg.Q_conf)
        valid_kf = valid_match & (Qk > tcfg.Q_conf)
        sample = None
        if tcfg.subsample > 1:
            if self._sample is None or self._sample.shape[0] != H * W:
                self._sample = subsample_mask(H, W, tcfg.subsample, device=idx.device)
            sample = self._sample
        gn = optimize_sim3(Xf, Xk_map, Qk, valid_opt, T_init, config=tcfg,
                           mode="calib" if cfg.use_calib else "ray", K=self.K, sample=sample)
        seen = torch.zeros(H * W, dtype=torch.bool, device=idx.device)
        seen[idx[valid_match]] = True
        match_frac = float(valid_kf.float().mean())
        unique_frac = float(seen.float().mean())
        if not gn.status.ok:
            self.mode = TrackerMode.RELOC
            self._reloc = (frame, frame_state)
            self._record(frame, -1, sim3.identity(dtype=torch.float64))
            return FrameResult(frame.frame_id, self.mode, sim3.compose(kf.T_WC, T_init), k, False, True, gn.status,
                               gn, match_frac, unique_frac, pf.X, pf.C)
        T_kf_f = gn.T
        T_WC = sim3.compose(kf.T_WC, T_kf_f)
        # Fuse the pair's keyframe points, moved into the keyframe frame by the estimate.
        X_kk = sim3.act(T_kf_f.to(device=pk.X.device, dtype=pk.X.dtype), pk.X)
        self.keyframes.update_map(k, fuse(kf.map_state(), X_kk, pk.C, mode=tcfg.filtering_mode,
                                          score=tcfg.filtering_score))
        new_kf = min(match_frac, unique_frac) < tcfg.match_frac_thresh
        if new_kf:
            k_new = self._new_keyframe(frame, T_WC, frame_state)
            self._record(frame, k_new, sim3.identity(dtype=torch.float64))
            k_out = k_new
        else:
            self._record(frame, k, T_kf_f)
            k_out = k
        return FrameResult(frame.frame_id, self.mode, T_WC, k_out, new_kf, False, gn.status, gn, match_frac,
                           unique_frac, pf.X, pf.C)
