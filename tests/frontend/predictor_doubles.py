"""Predictor doubles shared by the frontend's and the tuner's tests."""

from __future__ import annotations

import torch

from frontend.predictor import OracleConfig, OraclePredictor
from geometry.camera import Intrinsics


class VersionRecordingOracle:
    """The frontend's oracle geometry with a settable prompt: records ``(frame id, prompt version)`` for every
    frame it predicts (view 1 of a pair, or a mono view). ``prompt_shape``, when given, is checked on every
    ``set_prompt``."""

    def __init__(self, K: Intrinsics, *, config: OracleConfig | None = None,
                 prompt_shape: tuple[int, ...] | None = None) -> None:
        self.oracle = OraclePredictor(K, config=config)
        self.prompt_shape = prompt_shape
        self.version = 0
        self.calls: list[tuple[int, int]] = []  # (frame id, prompt version)

    def set_prompt(self, prompt: torch.Tensor, version: int) -> None:
        if self.prompt_shape is not None:
            assert tuple(prompt.shape) == self.prompt_shape
        self.version = version

    def mono(self, view):  # noqa: ANN001, ANN201
        self.calls.append((int(view.frame_id), self.version))
        return self.oracle.mono(view)

    def pair(self, view1, view2):  # noqa: ANN001, ANN201
        self.calls.append((int(view1.frame_id), self.version))
        return self.oracle.pair(view1, view2)
