"""Short real image sequences at tiny resolutions for the tuner tests (read from the shared data folder)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch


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
