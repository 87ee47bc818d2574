"""Numbered prompt versions and the atomic swap rule on the tracker side (shared by the tracker and the tuner, so it
lives below both; ``tuner.swap`` re-exports it).

The rule: the tracker only ever uses a *whole, numbered, validated* prompt version, and changes version only
between two frames.

* The tuner publishes a ``PromptVersion``: an immutable record holding its own private copy of the tensor, made
  once when the version is created and never written again. Publication is a single reference assignment under a
  lock (``PromptBoard``), or one whole message (``tuner.wire``) across processes, so a reader sees either the old
  version or the new one, never a half-written tensor.
* Non-finite tensors, wrong shapes and non-increasing version numbers are refused at every hand-over
  (``PromptVersion`` itself, ``PromptBoard.publish``, ``TrackerPrompt.offer``).
* ``TrackerPrompt.begin_frame()`` pins the version for the whole frame; ``swap()`` is refused while a frame is in
  progress. After a swap the caller must drop cached features computed with the old version (the version number
  returned tells it which features are stale).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from model.errors import PromptError
from model.prompts import check_prompt


@dataclass(frozen=True, eq=False)
class PromptVersion:
    """One published prompt.

    ``prompt`` is ``[n_enc_layers, n_tokens, dim]``; ``version`` counts from 0 (the initial prompt) and increases by
    one per accepted keyframe update; ``kf_id`` is the keyframe whose update produced it (None for the initial one).
    Build it with ``PromptVersion.snapshot`` so that it owns a private copy.
    """

    version: int
    prompt: Tensor
    kf_id: int | None = None
    meta: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.version, int) or self.version < 0:
            raise PromptError(f"prompt version must be a non-negative int, got {self.version!r}")
        check_prompt(self.prompt, finite=True)

    @classmethod
    def snapshot(cls, prompt: Tensor, *, version: int, kf_id: int | None = None,
                 meta: dict[str, float] | None = None) -> PromptVersion:
        """A version holding a detached private copy of ``prompt`` (later writes to ``prompt`` do not reach it)."""
        copy = prompt.detach().clone()
        copy.requires_grad_(False)
        return cls(version=version, prompt=copy, kf_id=kf_id, meta=dict(meta or {}))

    @classmethod
    def from_array(cls, prompt: np.ndarray, *, version: int) -> PromptVersion:
        """A validated version owning a float32 copy of the array ``prompt`` (a message's, a file's; raises
        ``model.errors.PromptError`` for a non-finite or mis-shaped tensor or a negative version)."""
        return cls(version=version, prompt=torch.from_numpy(np.array(prompt, np.float32)))

    @property
    def norm(self) -> float:
        """Frobenius norm of the prompt."""
        return float(self.prompt.norm())


class PromptBoard:
    """In-process publication point between a tuner (writer) and any number of readers (thread-safe)."""

    def __init__(self, initial: PromptVersion | None = None) -> None:
        self._lock = threading.Lock()
        self._latest = initial

    def publish(self, v: PromptVersion) -> None:
        """Make ``v`` the latest version. Its number must exceed the current one."""
        check_prompt(v.prompt, finite=True)
        with self._lock:
            if self._latest is not None:
                if v.version <= self._latest.version:
                    raise PromptError(f"prompt version {v.version} is not newer than the published "
                                     f"{self._latest.version}")
                check_prompt(v.prompt, like=self._latest.prompt, finite=True)
            self._latest = v

    def latest(self) -> PromptVersion | None:
        """The newest published version (a whole record), or None."""
        with self._lock:
            return self._latest


class TrackerPrompt:
    """The tracker's view of the prompt: one pinned version per frame, swaps only between frames.

    Typical loop::

        state.offer(board.latest())          # or a version decoded from a message, any time
        if (new := state.swap()) is not None:
            cache.drop_features_older_than(new.version)
        v = state.begin_frame()              # use v.prompt for every network call of this frame
        ...
        state.end_frame()
    """

    def __init__(self, initial: PromptVersion) -> None:
        check_prompt(initial.prompt, finite=True)
        self._current = initial
        self._candidate: PromptVersion | None = None
        self._in_frame = False
        self.swaps = 0
        """Number of swaps performed."""
        self.refused = 0
        """Number of offered versions refused (stale, wrong shape or non-finite)."""

    @property
    def current(self) -> PromptVersion:
        """The version in use (or to be used by the next frame)."""
        return self._current

    @property
    def in_frame(self) -> bool:
        """True between ``begin_frame`` and ``end_frame``."""
        return self._in_frame

    def offer(self, v: PromptVersion | None) -> bool:
        """Queue ``v`` for the next swap if it is a valid, newer version; returns whether it was accepted.
        May be called at any time (also mid-frame): nothing changes until ``swap``."""
        if v is None:
            return False
        newest = self._candidate or self._current
        try:
            check_prompt(v.prompt, like=self._current.prompt, finite=True)
        except PromptError:
            self.refused += 1
            return False
        if v.version <= newest.version:
            if v.version < newest.version:
                self.refused += 1
            return False
        self._candidate = v
        return True

    def discard_newer_than(self, version: int) -> bool:
        """Drop the queued version if its number exceeds ``version`` (it will not be swapped in); returns whether one
        was dropped. Offers stay open: the caller refuses newer ones itself."""
        if self._candidate is not None and self._candidate.version > version:
            self._candidate = None
            return True
        return False

    def swap(self) -> PromptVersion | None:
        """Between frames: switch to the queued version, if any, and return it (the caller then refreshes the cached
        features that depend on the prompt). Returns None when there is nothing newer."""
        if self._in_frame:
            raise PromptError("prompt swap requested in the middle of a frame; call swap() between end_frame() and "
                             "the next begin_frame()")
        v, self._candidate = self._candidate, None
        if v is None:
            return None
        self._current = v
        self.swaps += 1
        return v

    def begin_frame(self) -> PromptVersion:
        """Pin the current version for one frame and return it."""
        if self._in_frame:
            raise PromptError("begin_frame() called twice without end_frame()")
        self._in_frame = True
        return self._current

    def end_frame(self) -> None:
        """Release the frame pin; a swap may happen now."""
        if not self._in_frame:
            raise PromptError("end_frame() called without begin_frame()")
        self._in_frame = False
