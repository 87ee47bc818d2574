"""Fixtures of the tuner tests: short real image sequences at tiny resolutions, and the toy network."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from tuner_toynet import ToyNet


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: on the shared 2-core CPU, multi-threaded kernels stall under contention."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def load_frames(root: Path, *, kind: str, start: int, count: int, stride: int, width: int, height: int,
                dtype: torch.dtype = torch.float32) -> list[torch.Tensor]:
    """``count`` frames ``[3, height, width]`` in [-1, 1] from a shared sequence (``7scenes`` or ``tum``)."""
    if kind == "7scenes":
        files = sorted((root / "data" / "7scenes_redkitchen" / "seq-01").glob("frame-*.color.jpg"))
    else:
        files = sorted((root / "data" / "tum_fr3_long_office_household_excerpt" / "rgb").glob("*.png"))
    files = files[start::stride][:count]
    assert len(files) == count, f"only {len(files)} frames available"
    out = []
    for f in files:
        bgr = cv2.imread(str(f), cv2.IMREAD_COLOR)
        rgb = cv2.cvtColor(cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
        t = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).to(dtype) / 127.5 - 1.0
        out.append(t)
    return out


@pytest.fixture(scope="session")
def kitchen_small(shared_dir: Path) -> list[torch.Tensor]:
    """16 frames of 7-Scenes redkitchen (every 4th of the stored ones) at 32x32."""
    return load_frames(shared_dir, kind="7scenes", start=0, count=16, stride=4, width=32, height=32)


@pytest.fixture()
def toy() -> ToyNet:
    return ToyNet(dim=16, depth=2, patch=8, seed=0)
