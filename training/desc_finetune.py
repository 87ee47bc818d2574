"""The demo network's descriptor path: add the linear patch path and the detached confidence head, then fine-tune.

Two steps (``online3r-train-demo descpath``):

1. :func:`add_patch_path` turns a trained network into one with ``desc_patch = k`` and
   ``desc_conf_head = "detached"`` (:mod:`model.pixel_branch`): every existing weight is kept; the patch path is
   initialised from the principal components of ``k x k`` patches of training images
   (:func:`model.pixel_branch.pca_patch_filters`); ``desc_token_scale`` is set so that the token path's
   descriptor has ``token_ratio`` times the patch path's median norm (neither drowns the other); the refinement
   settings the tracker should use with this network are stored in its config (``refine_radius``,
   ``refine_dilation_max``).
2. :func:`finetune` trains only the descriptor path (pixel stem, patch path, local-feature MLP and fuse) and the
   detached confidence head, trunk and DPT frozen (the pointmaps do not change), on
   :func:`training.losses.matcher_descriptor_loss`: candidates exactly as the refinement searches them, soft
   targets of about a pixel, a coarse term, and the official confidence loss.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from model import MASt3R
from model.pixel_branch import pca_patch_filters
from training.data import AugmentConfig, make_batch, to_network_images
from training.losses import matcher_descriptor_loss
from training.pool import PairPool

TRAINABLE_PREFIXES = ("pixel_stem.", "patch_desc.", "downstream_head1.head_local_features.",
                      "downstream_head2.head_local_features.", "downstream_head1.local_fuse.",
                      "downstream_head2.local_fuse.", "downstream_head1.desc_conf_head.",
                      "downstream_head2.desc_conf_head.")
"""Parameters the descriptor fine-tune trains (everything else, trunk and DPT included, stays frozen)."""


@dataclass(frozen=True)
class DescPathConfig:
    """Settings of :func:`add_patch_path` and :func:`finetune`."""

    kernel: int = 9
    """Side of the patch path's convolution (pixels, odd)."""
    token_ratio: float = 0.5
    """Median norm of the scaled token descriptor relative to the patch path's."""
    pca_images: int = 256
    """Training images whose patches give the principal components."""
    radius: int = 3
    """Refinement half-width stored in the network (``MatchingConfig.radius``)."""
    dilation_max: int = 5
    """Refinement's first dilation stored in the network (``MatchingConfig.dilation_max``)."""
    steps: int = 300
    """Fine-tuning steps (0: only add the path)."""
    batch: int = 8
    """Pairs per step."""
    lr: float = 3e-4
    """AdamW learning rate of the descriptor path (cosine to 10 % over the steps, 20 warm-up steps)."""
    q_lr: float = 3e-3
    """Learning rate of the confidence head (it starts from a random init; same schedule)."""
    sigma: float = 0.5
    """Soft-target width of the fine window term (pixels; 0.5 puts about 60 % of the target on the true pixel,
    1.0 only 16 %, which measurably blurred the descriptors: matched within 2 px fell from 28 % to 10 %)."""
    coarse_weight: float = 0.5
    """Weight of the coarse (dilation_max) window term."""
    q_weight: float = 1.0
    """Weight of the official descriptor-confidence loss."""
    q_alpha: float = 10.0
    """Its alpha (official: 10)."""
    train_descriptors: bool = True
    """Train the descriptor path too (False: only the detached confidence head learns)."""
    seed: int = 0
    """Sampling seed."""
    threads: int = 1
    """torch CPU threads."""


def _token_and_patch_norms(net: MASt3R, pool: PairPool, n_pairs: int) -> tuple[float, float]:
    """Median norms of the token path's raw descriptor and the patch path's output over ``n_pairs`` pairs."""
    cfg = net.config
    tok, pat = [], []
    idx = np.arange(min(n_pairs, len(pool)))
    with torch.inference_mode():
        for start in range(0, idx.size, 8):
            raw = pool.batch(idx[start:start + 8])
            imgs = to_network_images(raw["rgb"][:, 0])
            f = net.encode(imgs)
            dec1, _ = net._decode(f, f)
            head = net.downstream_head1
            local = head.raw_local(dec1, grid=f.grid, pixels=f.pixels)
            patch = f.pixels[:, cfg.pixel_branch:]
            desc = local[:, :cfg.desc_dim] - patch  # the scaled token part (scale 1 while measuring)
            tok.append(desc.norm(dim=1).flatten())
            pat.append(patch.norm(dim=1).flatten())
    return float(torch.cat(tok).median()), float(torch.cat(pat).median())


def add_patch_path(net: MASt3R, pool: PairPool, *, config: DescPathConfig = DescPathConfig()) -> MASt3R:
    """A copy of ``net`` with the patch path (PCA-initialised), the detached confidence head and the refinement
    settings; every weight of ``net`` is kept (the confidence head starts from a small random init)."""
    if not net.config.pixel_branch:
        raise ValueError("the patch path travels with the pixel branch: this network has none")
    gen = torch.Generator().manual_seed(config.seed)
    cfg = replace(net.config, desc_patch=config.kernel, desc_conf_head="detached", desc_token_scale=1.0,
                  refine_radius=config.radius, refine_dilation_max=config.dilation_max)
    new = MASt3R(cfg)
    missing, unexpected = new.load_state_dict(net.state_dict(), strict=False)
    if unexpected or any(not (k.startswith("patch_desc.") or ".desc_conf_head." in k) for k in missing):
        raise ValueError(f"unexpected layout change: missing {missing}, unexpected {unexpected}")
    pick = torch.randperm(len(pool), generator=gen)[: config.pca_images].numpy()
    imgs = to_network_images(pool.batch(np.sort(pick))["rgb"][:, 0])
    weight, _ = pca_patch_filters(imgs, kernel=config.kernel, n_filters=cfg.desc_dim, generator=gen)
    with torch.no_grad():
        new.patch_desc.conv.weight.copy_(weight)
    tok, pat = _token_and_patch_norms(new, pool, 32)
    scale = config.token_ratio * pat / max(tok, 1e-12)
    new.config = replace(cfg, desc_token_scale=float(scale))
    for head in (new.downstream_head1, new.downstream_head2):
        head.cfg = new.config
    return new.optimise_layout().eval()


def _trainable(net: MASt3R, config: DescPathConfig) -> tuple[list[torch.nn.Parameter], list[torch.nn.Parameter]]:
    """(descriptor-path parameters, confidence-head parameters) to train; everything else is frozen."""
    desc, conf = [], []
    for name, p in net.named_parameters():
        is_conf = ".desc_conf_head." in name
        train = name.startswith(TRAINABLE_PREFIXES) and (config.train_descriptors or is_conf)
        p.requires_grad_(train)
        if train:
            (conf if is_conf else desc).append(p)
    return desc, conf


def finetune(net: MASt3R, pool: PairPool, *, config: DescPathConfig = DescPathConfig(),
             log_path: str | Path | None = None, max_minutes: float | None = None) -> list[dict]:
    """Fine-tune the descriptor path and confidence head of ``net`` in place; returns the logged rows."""
    torch.set_num_threads(config.threads)
    cfg = net.config
    desc_params, conf_params = _trainable(net, config)
    params = desc_params + conf_params
    groups = [{"params": desc_params, "base_lr": config.lr}, {"params": conf_params, "base_lr": config.q_lr}]
    opt = torch.optim.AdamW([g for g in groups if g["params"]], lr=config.lr, betas=(0.9, 0.95), weight_decay=0.0)
    gen = torch.Generator().manual_seed(config.seed + 7)
    rows: list[dict] = []
    sums: dict[str, float] = {}
    t0 = time.monotonic()
    net.train()
    for step in range(config.steps):
        warm = min(1.0, (step + 1) / 20)
        cos = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / max(1, config.steps)))
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * warm * cos
        idx = torch.randint(0, len(pool), (config.batch,), generator=gen).numpy()
        data = make_batch(pool.batch(idx), pool, augment=AugmentConfig(), gen=gen)
        v1, v2 = net.pair(data["img1"], data["img2"])
        loss, m = matcher_descriptor_loss(v1.desc, v2.desc, v1.desc_conf, v2.desc_conf, data["corr"],
                                          radius=cfg.refine_radius or 3, dilation_max=cfg.refine_dilation_max or 5,
                                          sigma=config.sigma, coarse_weight=config.coarse_weight,
                                          q_weight=config.q_weight, q_alpha=config.q_alpha, gen=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        for k, v in {"loss": float(loss.detach()), **{k: float(v) for k, v in m.items()}}.items():
            sums[k] = sums.get(k, 0.0) + v
        if (step + 1) % 20 == 0 or step + 1 == config.steps:
            n = 20 if (step + 1) % 20 == 0 else (step + 1) % 20
            row = {"step": step + 1, "wall_s": round(time.monotonic() - t0, 1),
                   **{k: round(v / n, 4) for k, v in sums.items()}}
            sums = {}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if log_path is not None:
                with open(log_path, "a") as fh:
                    fh.write(json.dumps(row) + "\n")
        if max_minutes is not None and time.monotonic() - t0 > 60 * max_minutes:
            break
    net.requires_grad_(False)
    net.eval()
    return rows


def config_dict(config: DescPathConfig) -> dict:
    """JSON-ready settings (for the checkpoint's provenance)."""
    return asdict(config)
