"""Training batches from a pair pool: curriculum selection, augmentation, ground truth, network input.

Augmentations (exact for the ground truth): swapping the two views (the pose is inverted), a horizontal flip of
both views (``T -> F T F`` with ``F = diag(-1, 1, 1)``, valid because the principal point is the image centre), and
a per-view brightness/contrast jitter (images only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model.preprocess import rgb_to_input
from training.pairs import pair_geometry
from training.pool import PairPool


@dataclass(frozen=True)
class CurriculumConfig:
    """Baseline curriculum: only pairs whose difficulty (motion / largest motion) is under a rising limit."""

    start: float = 0.3
    """Difficulty limit at step 0 (1.0 disables the curriculum)."""
    full_at: float = 0.4
    """Fraction of all training steps after which every pair is allowed."""

    def limit(self, step: int, total: int) -> float:
        """The difficulty limit at ``step`` of ``total`` (linear ramp from ``start`` to 1)."""
        if self.start >= 1.0 or total <= 0 or self.full_at <= 0:
            return 1.0
        frac = min(1.0, step / (self.full_at * total))
        return self.start + (1.0 - self.start) * frac


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation switches."""

    swap: bool = True
    """Swap the two views with probability 1/2."""
    flip: bool = True
    """Flip both views horizontally with probability 1/2."""
    jitter: float = 0.1
    """Brightness/contrast jitter amplitude (0 disables)."""


def select_indices(difficulty: np.ndarray, limit: float, batch: int, gen: torch.Generator) -> np.ndarray:
    """``batch`` pool indices drawn uniformly among pairs with ``difficulty <= limit`` (all if none qualifies)."""
    allowed = np.flatnonzero(difficulty <= limit + 1e-9)
    if allowed.size == 0:
        allowed = np.arange(difficulty.size)
    pick = torch.randint(0, allowed.size, (batch,), generator=gen).numpy()
    return allowed[pick]


def to_network_images(rgb: Tensor) -> Tensor:
    """``[..., H, W, 3]`` uint8 -> ``[..., 3, H, W]`` float32 in ``[-1, 1]`` (``model.preprocess.rgb_to_input``)."""
    return rgb_to_input(rgb)


def make_batch(raw: dict[str, Tensor], pool: PairPool, *, augment: AugmentConfig, gen: torch.Generator,
               device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """Network inputs and ground truth for a batch read by :meth:`PairPool.batch`.

    Returns ``img1, img2 [B, 3, H, W]`` in [-1, 1], ``pts1, pts2, pts2_own [B, H, W, 3]``, ``corr [B, H*W]``,
    ``pose [B, 4, 4]`` (T_c1_c2), all on ``device``.
    """
    rgb = raw["rgb"].to(device)
    depth = raw["depth"].to(device)
    pose = raw["pose"].to(device, torch.float32)
    b = rgb.shape[0]
    if augment.swap:
        s = (torch.rand(b, generator=gen) < 0.5).to(device)
        rgb = torch.where(s[:, None, None, None, None], rgb.flip(1), rgb)
        depth = torch.where(s[:, None, None, None], depth.flip(1), depth)
        pose = torch.where(s[:, None, None], torch.linalg.inv(pose), pose)
    if augment.flip:
        f = (torch.rand(b, generator=gen) < 0.5).to(device)
        rgb = torch.where(f[:, None, None, None, None], rgb.flip(3), rgb)
        depth = torch.where(f[:, None, None, None], depth.flip(3), depth)
        F = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], device=device))
        pose = torch.where(f[:, None, None], F @ pose @ F, pose)
    img = to_network_images(rgb)  # [B, 2, 3, H, W]
    if augment.jitter > 0:
        a = 1.0 + augment.jitter * (2 * torch.rand(b, 2, 1, 1, 1, generator=gen) - 1)
        c = augment.jitter * (2 * torch.rand(b, 2, 1, 1, 1, generator=gen) - 1)
        img = (img * a.to(device) + c.to(device)).clamp(-1, 1)
    geo = pair_geometry(depth[:, 0], depth[:, 1], pose, pool.pairs.camera())
    return {"img1": img[:, 0], "img2": img[:, 1], "pts1": geo["pts1"], "pts2": geo["pts2"],
            "pts2_own": geo["pts2_own"], "corr": geo["corr"], "pose": pose}
