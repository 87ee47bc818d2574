"""The backend process's keyframe stores (``frontend.keyframes.KeyframeStoreLike``), filled from ``KeyframeAdded``.

* :class:`SharedKeyframeStore` - the runtime's (local backend): keyframe arrays stay in the shared keyframe buffer
  and are read as zero-copy views through ``ipc.keyframe_reader.KeyframeReader``; the store holds per keyframe only
  what the backend adds: its pose (the backend writes ``T_world_cam``, mirrored into the buffer), the source frame's
  id and time, and the oracle's ground-truth pose. The global solve reads every keyframe's map at once with
  :meth:`SharedKeyframeStore.maps` (one zero-copy view while the keyframes fit one buffer chunk).
* :class:`MessageKeyframeStore` - without a shared buffer (a backend fed by messages only, as in tests): it keeps the
  arrays the messages brought.

Maps read from the buffer are the tracker's current ones (the newest keyframe keeps being fused while the backend
solves); each element is whole, a keyframe being written may be seen partly before and partly after one fusion.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from backend.errors import BackendError
from frontend.fusion import MapState
from frontend.keyframes import Keyframe, rgb_to_input
from geometry import sim3
from ipc.keyframe_reader import KeyframeReader

IMAGE_CACHE = 8
"""Network inputs (``img [3, H, W]``, derived from ``rgb``) the shared store keeps, newest used first: the keyframes
an edge search and a relocalisation touch, not every keyframe."""


def shared_tensor(arr: np.ndarray) -> torch.Tensor:
    """A zero-copy tensor over a read-only view of the shared buffer (never write to it: the tracker owns it)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # torch warns that the array is not writable: it is not written
        return torch.from_numpy(arr)


@dataclass
class _Entry:
    """What the backend adds to one keyframe."""

    frame_id: int
    timestamp: float
    T_WC: torch.Tensor
    T_WC_gt: torch.Tensor | None


class SharedKeyframeStore:
    """Keyframes over the shared buffer (see the module docstring)."""

    def __init__(self, reader: KeyframeReader) -> None:
        if not reader.shared:
            raise BackendError("SharedKeyframeStore needs a reader of the shared keyframe buffer")
        self.reader = reader
        self._entries: list[_Entry] = []
        self._img: OrderedDict[int, torch.Tensor] = OrderedDict()

    @property
    def buffer(self):  # noqa: ANN201 - the attached ipc.keyframe_buffer.KeyframeBuffer
        """The shared buffer (attached on first use)."""
        return self.reader.buffer()

    def __len__(self) -> int:
        return len(self._entries)

    def register(self, kf_id: int, *, frame_id: int, timestamp: float, T_WC: torch.Tensor,
                 T_WC_gt: torch.Tensor | None = None) -> None:
        """Add keyframe ``kf_id`` (must be the next id; its arrays are already in the buffer)."""
        if kf_id != len(self._entries):
            raise BackendError(f"register: keyframe {kf_id} arrived, expected {len(self._entries)}")
        self.reader.view(kf_id, "rgb")  # fails now, with the reader's message, if the slot is not there
        self._entries.append(_Entry(int(frame_id), float(timestamp), T_WC.to(torch.float64).clone(), T_WC_gt))

    def _image(self, i: int, rgb: torch.Tensor) -> torch.Tensor:
        img = self._img.get(i)
        if img is None:
            img = rgb_to_input(rgb)
            self._img[i] = img
            while len(self._img) > IMAGE_CACHE:
                self._img.popitem(last=False)
        else:
            self._img.move_to_end(i)
        return img

    def __getitem__(self, i: int) -> Keyframe:
        if not -len(self._entries) <= i < len(self._entries):
            raise BackendError(f"keyframe {i} is not in the backend's store ({len(self._entries)} keyframes)")
        i %= len(self._entries)
        e = self._entries[i]
        rgb = shared_tensor(self.reader.view(i, "rgb"))
        depth = shared_tensor(self.reader.view(i, "depth")) if self.reader.has("depth") else None
        return Keyframe(frame_id=e.frame_id, timestamp=e.timestamp, rgb=rgb, img=self._image(i, rgb), T_WC=e.T_WC,
                        X=shared_tensor(self.reader.view(i, "pointmap")).reshape(-1, 3),
                        C=shared_tensor(self.reader.view(i, "conf")).reshape(-1), depth=depth, T_WC_gt=e.T_WC_gt,
                        index=i)

    def map_version(self, i: int) -> int | None:
        """The write counter of keyframe ``i``'s map in the buffer (the tracker's fields; it grows with every fusion),
        or None while the tracker is writing it: equal counters mean an unchanged map (``backend.backend``'s map
        cache keys on it)."""
        v = self.buffer.version(i, "tracker")
        return None if v % 2 else v

    def map_arrays(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero-copy ``points [H*W, 3]`` and average confidence ``[H*W]`` of keyframe ``i`` (no keyframe object and
        no network input are made)."""
        return (shared_tensor(self.reader.view(i, "pointmap")).reshape(-1, 3),
                shared_tensor(self.reader.view(i, "conf")).reshape(-1))

    def maps(self, n: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Zero-copy ``points [n, H*W, 3]`` and average confidences ``[n, H*W]`` of keyframes ``0 .. n-1``, or None
        when they span buffer chunks (the caller then gathers them keyframe by keyframe)."""
        pts, conf = self.reader.slots("pointmap", n), self.reader.slots("conf", n)
        if pts is None or conf is None:
            return None
        return shared_tensor(pts).reshape(n, -1, 3), shared_tensor(conf).reshape(n, -1)

    def append(self, kf: Keyframe) -> int:
        raise BackendError("the tracker is the only appender of keyframes; the backend registers them")

    def pop_last(self) -> Keyframe:
        raise BackendError("the backend cannot remove keyframes from the shared buffer")

    def update_map(self, i: int, state: MapState) -> None:
        raise BackendError("the tracker owns keyframe maps; the backend only reads them")

    def set_poses(self, indices: Sequence[int], T_WC: torch.Tensor) -> None:
        """Set the poses ``[K, 8]`` of keyframes ``indices`` here and in the buffer."""
        T_WC = T_WC.reshape(-1, 8).to(torch.float64)
        for i, T in zip(indices, T_WC, strict=True):
            self._entries[int(i)].T_WC = T.clone()
        self.buffer.write_poses(list(indices), T_WC)

    def poses(self) -> torch.Tensor:
        if not self._entries:
            return sim3.identity(0, dtype=torch.float64)
        return torch.stack([e.T_WC for e in self._entries])


class MessageKeyframeStore:
    """Keyframes built from the arrays messages carry (no shared buffer); grows freely."""

    def __init__(self) -> None:
        self.keyframes: list[Keyframe] = []

    def __len__(self) -> int:
        return len(self.keyframes)

    def __getitem__(self, i: int) -> Keyframe:
        return self.keyframes[i]

    def append(self, kf: Keyframe) -> int:
        kf.index = len(self.keyframes)
        self.keyframes.append(kf)
        return kf.index

    def update_map(self, i: int, state: MapState) -> None:
        kf = self.keyframes[i]
        kf.X, kf.C, kf.N, kf.N_updates, kf.score = state.X.float(), state.C.float(), state.N, state.N_updates, \
            state.score

    def set_poses(self, indices: Sequence[int], T_WC: torch.Tensor) -> None:
        for i, T in zip(indices, T_WC, strict=True):
            self.keyframes[int(i)].T_WC = T.to(torch.float64).clone()

    def poses(self) -> torch.Tensor:
        if not self.keyframes:
            return sim3.identity(0, dtype=torch.float64)
        return torch.stack([kf.T_WC for kf in self.keyframes])

    def pop_last(self) -> Keyframe:
        return self.keyframes.pop()
