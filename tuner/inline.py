"""Inline synchronous mode: Algorithm 1 of the paper, step by step, in one process (deterministic).

For each frame t >= 1 (``run_inline``):

1. tracking forward with the current prompt P_t; its keyframe prediction is fused into K^l's pointmap (Eq. 3);
2. if t is a keyframe (here: every ``keyframe_every``-th frame), K^(l-1)'s fused pointmap is complete: it is handed
   to the tuner, K^l = I^t is registered, and the tuner's update (``PromptTuner.tune_keyframe``) runs right away;
3. the new prompt version is swapped in before frame t+1 (``TrackerPrompt``), never during frame t.

Fusion here is pose-free: the keyframe's prediction comes from view 1 of the pair (K^l, I^t), which the network
already expresses in K^l's camera frame, so Eq. 3 applies with T = identity:
``X̃ ← (C̃·X̃ + c·X) / (C̃ + c)``, ``C̃ ← C̃ + c``. (Algorithm 1 runs the pair as (I^t, K^l) and transforms K^l's
points with the tracked pose T_lt; the frontend's fusion does that in the full system.) A new keyframe's pointmap
starts from its prediction in the pair (I^t, K^(l-1)) (view 1), as MASt3R-SLAM initialises it from tracking;
frame 0's from the pair (I^0, I^0).
The fused confidence is the running sum of confidences (the paper's C̃).

This is not a tracking loop and does not use the shared one (``frontend.loop.track_frames``): there is no tracker,
no pose and a fixed keyframe schedule, so the tuner's steps can be checked on their own, deterministically. Tuning
inside tracking is ``tuner.tracking_run.track_with_tuning``, on the shared loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from tuner.config import TunerError
from tuner.net import PromptableNet
from tuner.swap import TrackerPrompt
from tuner.tuner import PromptTuner, StepStats


@dataclass
class FusedKeyframe:
    """A keyframe of an inline run: frame index, image ``[3, H, W]``, fused pointmap ``[H, W, 3]`` (own frame) and
    fused (summed) confidence ``[H, W]``, number of predictions fused."""

    frame_index: int
    image: Tensor
    pts: Tensor
    conf: Tensor
    n_fused: int = 1

    def fuse(self, pts: Tensor, conf: Tensor) -> None:
        """Eq. 3 with T = identity: confidence-weighted running average."""
        c = conf.unsqueeze(-1)
        self.pts = (self.conf.unsqueeze(-1) * self.pts + c * pts) / (self.conf.unsqueeze(-1) + c)
        self.conf = self.conf + conf
        self.n_fused += 1


@dataclass
class InlineResult:
    """Outcome of ``run_inline``."""

    keyframes: list[FusedKeyframe]
    """The keyframes in order (kf_id = position)."""
    stats: list[StepStats] = field(default_factory=list)
    """Tuner statistics, one per keyframe after the first."""
    frame_versions: list[int] = field(default_factory=list)
    """Prompt version used by each frame (frame 0 included)."""


@torch.no_grad()
def _predict(net: PromptableNet, a: Tensor, b: Tensor, prompt: Tensor) -> tuple[Tensor, Tensor]:
    fa, fb = net.encode(a.unsqueeze(0), prompt=prompt), net.encode(b.unsqueeze(0), prompt=prompt)
    if hasattr(net, "pointmap1"):
        pts, conf = net.pointmap1(fa, fb)  # type: ignore[attr-defined]
    else:
        v1, _ = net.decode(fa, fb)
        pts, conf = v1.pts3d, v1.conf
    return pts[0].detach().clone(), conf[0].detach().clone()


def run_inline(frames: Sequence[Tensor], *, tuner: PromptTuner, keyframe_every: int,
               first_kf_id: int = 0) -> InlineResult:
    """Run Algorithm 1 over ``frames`` (each ``[3, H, W]`` in [-1, 1]) with ``tuner`` (its network, config and
    current prompt). Frame 0 is the first keyframe; frames ``k·keyframe_every`` are the next ones. With the tuner in
    mode ``off`` this is the untuned baseline (the prompt stays what it was). Keyframe ids given to the tuner are
    ``first_kf_id + position``."""
    if keyframe_every < 1:
        raise TunerError(f"keyframe_every must be >= 1, got {keyframe_every}")
    if len(frames) < 1:
        raise TunerError("run_inline needs at least one frame")
    net = tuner.net
    state = TrackerPrompt(tuner.latest)
    res = InlineResult(keyframes=[])
    v = state.begin_frame()
    pts, conf = _predict(net, frames[0], frames[0], v.prompt)
    res.keyframes.append(FusedKeyframe(0, frames[0], pts, conf))
    tuner.add_keyframe(kf_id=first_kf_id, image=frames[0], pts=pts, conf=conf)
    res.frame_versions.append(v.version)
    state.end_frame()
    for t in range(1, len(frames)):
        v = state.begin_frame()
        kf = res.keyframes[-1]
        pts, conf = _predict(net, kf.image, frames[t], v.prompt)
        kf.fuse(pts, conf)
        if t % keyframe_every == 0:
            # K^(l-1) is complete; the new keyframe's pointmap starts from its prediction against K^(l-1)
            pts, conf = _predict(net, frames[t], kf.image, v.prompt)
            kf_id = first_kf_id + len(res.keyframes)
            tuner.update_pointmap(kf_id=kf_id - 1, pts=kf.pts, conf=kf.conf)
            res.keyframes.append(FusedKeyframe(t, frames[t], pts, conf))
            tuner.add_keyframe(kf_id=kf_id, image=frames[t], pts=pts, conf=conf)
            stats = tuner.step()
            if stats is not None:
                res.stats.append(stats)
        res.frame_versions.append(v.version)
        state.end_frame()
        state.offer(tuner.latest)
        state.swap()
    last = first_kf_id + len(res.keyframes) - 1
    tuner.update_pointmap(kf_id=last, pts=res.keyframes[-1].pts, conf=res.keyframes[-1].conf)
    return res
