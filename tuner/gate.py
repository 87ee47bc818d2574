"""Acceptance gate of the tuner (not in the paper, ``TuningConfig.gate``): a new prompt version is published only if,
on the newest keyframe pair, the quantity the tracker's keyframe rule reads is not worse than with the current one.

The pair is the one the tracker decoded when it made K^l a keyframe: K^l as the frame (view 1) against K^(l-1) as the
keyframe (view 2). Both views are decoded in full, matched as the tracker matches (``frontend.matching.match`` with
the run's matching settings, eager kernels, identity warm start), and scored as the tracker's keyframe rule:
``min(match_frac, unique_frac)``, with ``match_frac`` the share of keyframe pixels with a valid match of quality
``sqrt(Q_frame·Q_kf) > Q_conf`` and ``unique_frac`` the share of frame pixels that some valid match lands on
(``frontend.tracker``). A prompt that lowers it makes the tracker create keyframes more often and track on fewer
matches.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from frontend.config import FrontendConfig
from frontend.matching import match, match_quality
from tuner.config import TunerError
from tuner.net import PromptableNet
from tuner.objective import KeyframeData


def gate_settings(frontend: FrontendConfig | None, net: PromptableNet) -> tuple[object, float]:
    """The matching settings (the run's, resolved for ``net`` as the tracker resolves them, eager kernels so the
    tuner compiles nothing) and the tracker's ``Q_conf`` the gate scores with."""
    fe = frontend if frontend is not None else FrontendConfig()
    matching = replace(fe.matching.resolved(getattr(net, "config", None)), refine_compile=None, match_compile=None)
    return matching, float(fe.tracking.Q_conf)


def keyframe_score(net: PromptableNet, prompt: Tensor, frame: KeyframeData, keyframe: KeyframeData, *,
                   matching: object, q_conf: float) -> float:
    """``min(match_frac, unique_frac)`` of the pair (``frame`` as view 1, ``keyframe`` as view 2) under ``prompt``
    (module docstring), in [0, 1]; higher = the tracker keeps its keyframe longer."""
    with torch.no_grad():
        imgs = torch.stack([frame.image, keyframe.image]).to(device=prompt.device, dtype=prompt.dtype)
        feats = net.encode(imgs, prompt=prompt.detach())
        if not hasattr(feats, "select"):
            raise TunerError("tuning.gate needs the model package's network (features with select, views with "
                             "descriptors)")
        v1, v2 = net.decode(feats.select(slice(0, 1)), feats.select(slice(1, 2)))
        if not hasattr(v1, "desc"):
            raise TunerError("tuning.gate needs a network that predicts descriptors and their confidence")
        m = match(v1.pts3d.float(), v2.pts3d.float(), v1.desc.float(), v2.desc.float(),
                  config=matching)  # type: ignore[arg-type]
        q = match_quality(v1.desc_conf.float().reshape(1, -1), v2.desc_conf.float().reshape(1, -1), m.idx)
        idx, valid = m.idx[0], m.valid[0]
        match_frac = float((valid & (q[0] > q_conf)).float().mean())
        seen = torch.zeros(idx.shape[0], dtype=torch.bool, device=idx.device)
        seen[idx[valid]] = True
        return min(match_frac, float(seen.float().mean()))
