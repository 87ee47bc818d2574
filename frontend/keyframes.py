"""Frames, keyframes and the in-process keyframe store.

Every field is a plain tensor or number, so that the runtime can back the store with shared memory
(``ipc.keyframe_buffer``) without changing the tracker. Shapes: images ``rgb uint8 [H, W, 3]``, network input
``img float32 [3, H, W]`` in ``[-1, 1]``, canonical pointmap ``X float32 [H*W, 3]`` in the keyframe's own camera
frame, accumulated confidence ``C float32 [H*W]`` (``C/N`` is the average), poses ``float64 [8]`` Sim(3)
``T_world_cam`` (``[t, q_xyzw, s]``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch

from frontend.errors import FrontendError
from frontend.fusion import MapState
from geometry import sim3
from model.preprocess import rgb_to_input

__all__ = ["Frame", "Keyframe", "KeyframeStore", "KeyframeStoreLike", "rgb_to_input"]


@dataclass
class Frame:
    """One input frame at the working resolution, as the tracker receives it."""

    frame_id: int
    """Index of the frame in the (subsampled) stream."""
    timestamp: float
    """Timestamp in seconds (as the source gives it)."""
    rgb: torch.Tensor
    """``uint8 [H, W, 3]`` image."""
    img: torch.Tensor | None = None
    """``float32 [3, H, W]`` network input in ``[-1, 1]``; derived from ``rgb`` when None."""
    depth: torch.Tensor | None = None
    """``float32 [H, W]`` metres (0 = invalid), when the source has depth (used by the oracle predictor only)."""
    T_WC_gt: torch.Tensor | None = None
    """``float64 [8]`` ground-truth ``T_world_cam`` when known (used by the oracle predictor only)."""

    def __post_init__(self) -> None:
        if self.img is None:
            self.img = rgb_to_input(self.rgb)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])


@dataclass
class Keyframe:
    """A keyframe: the frame's inputs, its canonical fused pointmap and its world pose."""

    frame_id: int
    """Index of the source frame in the stream."""
    timestamp: float
    """Timestamp of the source frame, seconds."""
    rgb: torch.Tensor
    """``uint8 [H, W, 3]``."""
    img: torch.Tensor | None
    """``float32 [3, H, W]`` network input in ``[-1, 1]``; None once the tracker process handed a final keyframe's
    arrays to the shared buffer (``frontend.worker.FrontendFrameTracker.share_keyframe``: only the current keyframe
    is paired with frames; derive it with ``rgb_to_input(rgb)`` when needed)."""
    T_WC: torch.Tensor
    """``float64 [8]`` Sim(3) ``T_world_cam`` (the backend may move it)."""
    X: torch.Tensor
    """``float32 [H*W, 3]`` canonical points in the keyframe's camera frame."""
    C: torch.Tensor
    """``float32 [H*W]`` accumulated confidence."""
    N: int = 1
    """Number of fused maps (``C/N`` = average confidence)."""
    N_updates: int = 1
    """Number of fusion calls."""
    score: float = float("nan")
    """Confidence score of the stored map (``best_score`` fusion only)."""
    depth: torch.Tensor | None = None
    """``float32 [H, W]`` sensor depth if the source had it (oracle predictor only)."""
    T_WC_gt: torch.Tensor | None = None
    """``float64 [8]`` ground-truth pose if known (oracle predictor only)."""
    index: int = -1
    """Position in the keyframe store (set by :meth:`KeyframeStore.append`)."""

    @classmethod
    def from_frame(cls, frame: Frame, *, T_WC: torch.Tensor, state: MapState) -> Keyframe:
        """A keyframe made of ``frame`` with pose ``T_WC [8]`` and the canonical map ``state``."""
        assert frame.img is not None
        return cls(frame_id=frame.frame_id, timestamp=frame.timestamp, rgb=frame.rgb, img=frame.img,
                   T_WC=T_WC.to(torch.float64).clone(), X=state.X.float(), C=state.C.float(), N=state.N,
                   N_updates=state.N_updates, score=state.score, depth=frame.depth, T_WC_gt=frame.T_WC_gt)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])

    def map_state(self) -> MapState:
        """The fusion state of the canonical map."""
        return MapState(X=self.X, C=self.C, N=self.N, N_updates=self.N_updates, score=self.score)

    def average_conf(self) -> torch.Tensor:
        """``C / N`` (``[H*W]``)."""
        return self.map_state().average_conf()


@runtime_checkable
class KeyframeStoreLike(Protocol):
    """What the tracker and backend need from a keyframe store (in-process or shared memory)."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Keyframe: ...

    def append(self, kf: Keyframe) -> int: ...

    def update_map(self, i: int, state: MapState) -> None: ...

    def set_poses(self, indices: Sequence[int], T_WC: torch.Tensor) -> None: ...

    def poses(self) -> torch.Tensor: ...

    def pop_last(self) -> Keyframe: ...


@dataclass
class KeyframeStore:
    """In-process keyframe store (a growing list; no fixed capacity)."""

    keyframes: list[Keyframe] = field(default_factory=list)
    """The keyframes in insertion order (index = position)."""

    def __len__(self) -> int:
        return len(self.keyframes)

    def _check(self, i: int) -> int:
        if not -len(self.keyframes) <= i < len(self.keyframes):
            raise FrontendError(f"keyframe index {i} out of range (store has {len(self.keyframes)} keyframes)")
        return i % len(self.keyframes)

    def __getitem__(self, i: int) -> Keyframe:
        return self.keyframes[self._check(i)]

    def append(self, kf: Keyframe) -> int:
        """Add a keyframe; returns its index."""
        if self.keyframes and self.keyframes[0].shape != kf.shape:
            raise FrontendError(f"keyframe size {kf.shape} differs from the store's {self.keyframes[0].shape}")
        kf.index = len(self.keyframes)
        self.keyframes.append(kf)
        return kf.index

    def update_map(self, i: int, state: MapState) -> None:
        """Write a fused canonical map back into keyframe ``i``."""
        kf = self[i]
        kf.X, kf.C, kf.N, kf.N_updates, kf.score = state.X.float(), state.C.float(), state.N, state.N_updates, \
            state.score

    def set_poses(self, indices: Sequence[int], T_WC: torch.Tensor) -> None:
        """Set ``T_WC [len(indices), 8]`` of the given keyframes (what the backend does after optimisation)."""
        T_WC = T_WC.reshape(-1, 8)
        if T_WC.shape[0] != len(indices):
            raise FrontendError(f"set_poses: {len(indices)} indices but {T_WC.shape[0]} poses")
        for i, T in zip(indices, T_WC, strict=True):
            self[int(i)].T_WC = T.to(torch.float64).clone()

    def poses(self) -> torch.Tensor:
        """All keyframe poses ``[n, 8]`` float64."""
        if not self.keyframes:
            return sim3.identity(0, dtype=torch.float64)
        return torch.stack([kf.T_WC for kf in self.keyframes])

    def pop_last(self) -> Keyframe:
        """Remove and return the last keyframe (a failed relocalisation attempt)."""
        if not self.keyframes:
            raise FrontendError("pop_last: the keyframe store is empty")
        return self.keyframes.pop()
