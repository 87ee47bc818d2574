"""Measuring what tuning is for: the consistency losses of a fixed prompt on a sequence, without updating it.

``consistency_on_sequence`` runs the inline Algorithm 1 with tuning off (the prompt stays fixed), so every keyframe
gets the fused pointmap that prompt produces, then measures on the chosen keyframes:

* local: L_local of K^l's predecessor, i.e. the fused pointmap of K^(l-1) against the fresh prediction of K^(l-1)
  from (K^(l-1), K^l), for every evaluated K^l;
* global: L_global of K^l averaged over up to ``n_pairs`` pairs (h1, h2) of distinct earlier keyframes, drawn with a
  fixed seed, so that two prompts are compared on exactly the same pairs;
* the same two figures divided by the mean point distance ‖X‖ of the fused pointmaps involved (scale-free, so that a
  prompt cannot look better just by shrinking the whole reconstruction).
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from tuner.config import TunerError, TuningConfig
from tuner.inline import run_inline
from tuner.net import PromptableNet
from tuner.swap import PromptVersion
from tuner.tuner import PromptTuner


@dataclass
class Consistency:
    """Mean consistency losses over the evaluated keyframes (network units; ``*_rel`` divided by mean ‖X‖)."""

    local: float
    global_: float
    local_rel: float
    global_rel: float
    per_keyframe: list[dict[str, float | None]] = field(default_factory=list)
    """``{"kf_id", "local", "global"}`` per evaluated keyframe."""


def _mean_norm(pts: Tensor) -> float:
    n = pts.norm(dim=-1)
    n = n[torch.isfinite(n)]
    return float(n.mean()) if n.numel() else 1.0


@torch.no_grad()
def consistency_on_sequence(net: PromptableNet, frames: Sequence[Tensor], *, prompt: Tensor, keyframe_every: int,
                            eval_from_kf: int, config: TuningConfig | None = None, n_pairs: int = 6,
                            seed: int = 0) -> Consistency:
    """Consistency of ``prompt`` ``[L, N, D]`` on ``frames`` (``[3, H, W]`` each), measured on keyframes with
    position >= ``eval_from_kf`` (and >= 1; the global term needs >= 2). ``config`` sets reduction and masks (its
    mode is ignored: nothing is updated)."""
    cfg = replace(config or TuningConfig(), mode="off")
    tuner = PromptTuner(net, config=cfg, initial=PromptVersion.snapshot(prompt, version=0))
    res = run_inline(frames, tuner=tuner, keyframe_every=keyframe_every)
    ids = tuner.keyframe_ids
    rng = random.Random(seed)
    rows: list[dict[str, float | None]] = []
    loc, glo, loc_rel, glo_rel = [], [], [], []
    for i in range(max(1, eval_from_kf), len(ids)):
        earlier = ids[:i]
        all_pairs = [(a, b) for j, a in enumerate(earlier) for b in earlier[j + 1:]]
        pairs = rng.sample(all_pairs, min(n_pairs, len(all_pairs)))
        m = tuner.measure(ids[i], h_pairs=pairs)
        rows.append({"kf_id": float(ids[i]), **m})
        if m["local"] is not None:
            loc.append(m["local"])
            loc_rel.append(m["local"] / _mean_norm(res.keyframes[i - 1].pts))
        if m["global"] is not None:
            glo.append(m["global"])
            glo_rel.append(m["global"] / _mean_norm(res.keyframes[i].pts))
    if not loc or not glo:
        raise TunerError(f"nothing to measure: {len(ids)} keyframes, evaluation from keyframe {eval_from_kf}; use a "
                         f"longer sequence or a smaller keyframe_every")

    def mean(x: list[float]) -> float:
        return sum(x) / len(x)

    return Consistency(local=mean(loc), global_=mean(glo), local_rel=mean(loc_rel), global_rel=mean(glo_rel),
                       per_keyframe=rows)
