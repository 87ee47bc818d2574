"""The atomic swap rule: whole numbered versions only, between frames only, never a non-finite tensor."""

from __future__ import annotations

import threading

import pytest
import torch

from model.errors import PromptError
from tuner.swap import PromptBoard, PromptVersion, TrackerPrompt


def _v(version: int, value: float = 0.0, shape: tuple[int, int, int] = (3, 4, 8)) -> PromptVersion:
    return PromptVersion.snapshot(torch.full(shape, value), version=version)


def test_snapshot_owns_its_tensor() -> None:
    src = torch.zeros(2, 3, 4)
    v = PromptVersion.snapshot(src, version=1)
    src.add_(5.0)
    assert float(v.prompt.abs().sum()) == 0.0


def test_non_finite_and_malformed_versions_are_refused() -> None:
    bad = torch.zeros(2, 3, 4)
    bad[1, 2, 3] = float("nan")
    with pytest.raises(PromptError, match="non-finite"):
        PromptVersion.snapshot(bad, version=1)
    with pytest.raises(PromptError, match="n_enc_layers"):
        PromptVersion.snapshot(torch.zeros(3, 4), version=1)
    with pytest.raises(PromptError, match="non-negative"):
        PromptVersion.snapshot(torch.zeros(1, 1, 1), version=-1)


def test_board_refuses_stale_versions_and_shape_changes() -> None:
    board = PromptBoard(_v(0))
    board.publish(_v(1))
    with pytest.raises(PromptError, match="not newer"):
        board.publish(_v(1))
    with pytest.raises(PromptError, match="does not match"):
        board.publish(_v(2, shape=(3, 5, 8)))
    assert board.latest().version == 1


def test_tracker_swaps_only_between_frames_and_only_newer_versions() -> None:
    state = TrackerPrompt(_v(0))
    v = state.begin_frame()
    assert state.offer(_v(2, 1.0))            # offered mid-frame: queued, not applied
    assert state.current is v
    with pytest.raises(PromptError, match="middle of a frame"):
        state.swap()
    state.end_frame()
    assert state.offer(_v(1, 9.0)) is False    # older than the queued one
    new = state.swap()
    assert new is not None and new.version == 2 and state.current.version == 2
    assert state.swap() is None
    bad = PromptVersion(version=5, prompt=torch.zeros(3, 4, 8))
    bad.prompt[0, 0, 0] = float("inf")         # corrupted after construction: refused at hand-over
    assert state.offer(bad) is False and state.refused == 2
    assert state.offer(_v(6, shape=(3, 4, 9))) is False


def test_concurrent_publication_tracker_sees_only_whole_numbered_versions() -> None:
    """A writer thread publishes versions whose every entry equals the version number; a tracker thread keeps
    swapping between frames and checks, for every network call of a frame, that the prompt is whole (all entries
    equal its version number), that the version does not change mid-frame and that versions never go back."""
    shape = (4, 16, 32)
    board = PromptBoard(_v(0, 0.0, shape=shape))
    n_versions = 300
    errors: list[str] = []
    stop = threading.Event()

    def writer() -> None:
        try:
            for k in range(1, n_versions + 1):
                board.publish(_v(k, float(k), shape=shape))
        except Exception as e:  # noqa: BLE001 - reported through errors
            errors.append(f"writer failed: {e!r}")
            stop.set()

    def tracker() -> None:
        state = TrackerPrompt(board.latest())
        last = 0
        while state.current.version < n_versions and not stop.is_set():
            state.offer(board.latest())
            state.swap()
            v = state.begin_frame()
            for _ in range(3):  # several network calls in one frame
                p = v.prompt
                if not bool((p == float(v.version)).all()):
                    errors.append(f"half-written prompt at version {v.version}")
                if state.current is not v:
                    errors.append("version changed mid-frame")
            if v.version < last:
                errors.append("version went back")
            last = v.version
            state.end_frame()

    w = threading.Thread(target=writer, daemon=True)
    t = threading.Thread(target=tracker, daemon=True)
    t.start()
    w.start()
    w.join(20)
    t.join(20)
    stop.set()
    assert not w.is_alive() and not t.is_alive()
    assert errors == []
