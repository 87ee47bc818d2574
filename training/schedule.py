"""Learning-rate schedule: linear warm-up, then cosine decay to a floor (a pure function of the step)."""

from __future__ import annotations

import math


def lr_at(step: int, *, base_lr: float, warmup: int, total: int, min_ratio: float = 0.1) -> float:
    """Learning rate at optimizer step ``step`` (0-based) of ``total``.

    Linear from ``base_lr / warmup`` to ``base_lr`` over the first ``warmup`` steps, then a half cosine down to
    ``min_ratio * base_lr`` at ``total``; constant at the floor after ``total``.
    """
    if total <= 0 or base_lr < 0 or warmup < 0 or not 0 <= min_ratio <= 1:
        raise ValueError("lr_at needs total > 0, base_lr >= 0, warmup >= 0 and 0 <= min_ratio <= 1")
    if step < warmup:
        return base_lr * (step + 1) / warmup
    span = max(1, total - warmup)
    frac = min(1.0, (step - warmup) / span)
    return base_lr * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))
