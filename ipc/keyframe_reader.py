"""Where a process gets a keyframe's arrays: the one reader every worker uses.

The shared keyframe buffer (``ipc.keyframe_buffer``) holds the only copy of keyframe arrays (``rgb``, ``pointmap``,
``conf``, ``depth``) for the processes of one machine; ``KeyframeAdded`` / ``KeyframeUpdated`` messages carry ids,
poses and versions, and arrays only when a worker on another machine takes part (``runtime.remote_roles``: it has no
shared memory). :class:`KeyframeReader` hides the difference:

* a local process (the buffer's directory given) reads from the buffer: :meth:`KeyframeReader.read` returns
  consistent copies (seqlock), :meth:`KeyframeReader.view` / :meth:`KeyframeReader.slots` zero-copy views; message
  arrays are ignored, so nothing is held twice;
* a remote process (no directory) takes the arrays from the message.

**One error policy.** A keyframe that cannot be resolved (no buffer appeared within ``attach_timeout_s``, the slot is
not in it, or a remote process got a message without arrays) raises :class:`KeyframeUnavailable`, whose message says
which keyframe, which fields and why. Callers decide what that means for them: the backend and the tuner stop (their
state would be wrong), the viewer skips drawing that keyframe.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ipc.keyframe_buffer import KeyframeBuffer, KeyframeBufferError

ARRAY_FIELDS = ("rgb", "pointmap", "conf", "depth")
"""Keyframe fields that are arrays (held by the buffer; in messages only for remote workers)."""


class KeyframeUnavailable(KeyframeBufferError):
    """A keyframe's arrays cannot be resolved (see the module docstring)."""


class KeyframeReader:
    """Resolves keyframe arrays for one process (see the module docstring)."""

    def __init__(self, directory: str | Path | None, *, role: str, attach_timeout_s: float = 5.0) -> None:
        """``directory``: the shared buffer's (local process) or None (remote process); ``role``: the process's
        buffer role (``backend``, ``tuner``, ``viewer``, ``app``); ``attach_timeout_s``: how long the first read waits
        for the tracker to create the buffer."""
        self.directory = None if directory is None else Path(directory)
        self.role = role
        self.attach_timeout_s = float(attach_timeout_s)
        self._buffer: KeyframeBuffer | None = None

    @property
    def shared(self) -> bool:
        """True when this process reads the shared buffer (it has its directory)."""
        return self.directory is not None

    def buffer(self) -> KeyframeBuffer:
        """The attached buffer (attached on first use, waiting up to ``attach_timeout_s``)."""
        if self.directory is None:
            raise KeyframeUnavailable("this process has no shared keyframe buffer (a remote worker); keyframe arrays "
                                      "must come in the messages")
        if self._buffer is None:
            try:
                self._buffer = KeyframeBuffer.attach(self.directory, role=self.role, timeout_s=self.attach_timeout_s)
            except KeyframeBufferError as exc:
                raise KeyframeUnavailable(str(exc)) from exc
        return self._buffer

    def _slot(self, kf_id: int) -> KeyframeBuffer:
        buf = self.buffer()
        if not 0 <= kf_id < len(buf):
            raise KeyframeUnavailable(f"keyframe {kf_id} is not in the shared keyframe buffer (it holds {len(buf)}); "
                                      "the tracker publishes a slot before announcing it, so this is a protocol error")
        return buf

    def read(self, kf_id: int, *names: str, msg: Any = None) -> dict[str, np.ndarray]:
        """Consistent copies of fields ``names`` of keyframe ``kf_id``: from the buffer (local process), else from
        ``msg`` (a ``KeyframeAdded`` / ``KeyframeUpdated`` with those array fields)."""
        if not names:
            raise ValueError("read: name at least one field")
        if self.directory is not None:
            return self._slot(kf_id).read(kf_id, *names)
        got = {n: getattr(msg, n, None) for n in names}
        missing = [n for n, v in got.items() if v is None]
        if missing:
            raise KeyframeUnavailable(
                f"keyframe {kf_id}: the message carries no {missing} and this process has no shared buffer; a remote "
                "worker needs a run started with its role in --remote, so that the tracker sends keyframe arrays")
        return {n: np.array(v) for n, v in got.items()}

    def view(self, kf_id: int, name: str) -> np.ndarray:
        """Zero-copy view of one field of keyframe ``kf_id`` in the buffer (read-only unless this role owns it)."""
        return self._slot(kf_id).view(kf_id, name)

    def slots(self, name: str, n: int) -> np.ndarray | None:
        """Zero-copy view ``[n, ...]`` of field ``name`` of keyframes ``0 .. n-1``, or None when they span chunks
        (``KeyframeBuffer.slots``)."""
        self._slot(n - 1)
        return self.buffer().slots(name, n)

    def has(self, name: str) -> bool:
        """True when the buffer's layout has field ``name`` (e.g. ``depth`` in oracle runs); False without one."""
        return self.directory is not None and name in self.buffer().fields

    def close(self) -> None:
        """Unmap the buffer (views handed out stay valid until dropped)."""
        if self._buffer is not None:
            self._buffer.close()
            self._buffer = None
