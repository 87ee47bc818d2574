"""The training loop: AdamW with warm-up + cosine decay, resumable, with a progress bar and learning curves.

A run lives in one folder (``TrainConfig.out``): ``last.pt`` (everything needed to resume exactly: weights,
optimizer state, step, sampling-generator state, learning curves) and ``log.jsonl`` (one JSON object per logging
period: step, pairs seen, wall time, learning rate, smoothed losses and metrics; validation rows carry
``"val": true``). Running the same command again resumes from ``last.pt``.
"""

from __future__ import annotations

import json
import math
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import asdict
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from model.checkpoint import read_checkpoint
from model.config import MASt3RConfig
from model.network import MASt3R
from model.views import View
from training.checkpoint import load_train_checkpoint, save_train_checkpoint
from training.config import TrainConfig
from training.data import make_batch, select_indices
from training.evaluate import evaluate_pairs
from training.losses import descriptor_loss, regression_loss
from training.pool import PairPool
from training.presets import train_preset
from training.schedule import lr_at


def init_weights(net: nn.Module, *, seed: int) -> None:
    """Xavier-uniform linear layers with zero bias, unit/zero LayerNorms (the CroCo/DUSt3R initialisation)."""
    gen = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, nn.Linear):
            bound = math.sqrt(6.0 / (m.in_features + m.out_features))
            with torch.no_grad():
                m.weight.copy_(torch.rand(m.weight.shape, generator=gen) * 2 * bound - bound)
                if m.bias is not None:
                    m.bias.zero_()
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def build_trainable(cfg: MASt3RConfig, *, seed: int, device: torch.device | str) -> MASt3R:
    """A freshly initialised network in training mode with every parameter trainable."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # the default init of the conv layers
        net = MASt3R(cfg)
    init_weights(net, seed=seed)
    return net.to(device).requires_grad_(True).train()


def _checkpoint_tensors(path: str) -> dict[str, torch.Tensor]:
    """The network tensors of a training checkpoint (``.pt``) or an Online3R ``.safetensors`` file."""
    if path.endswith(".pt"):
        return load_train_checkpoint(path)["model"]
    return read_checkpoint(path)[1]


def copy_matching(net: nn.Module, state: dict[str, torch.Tensor]) -> tuple[int, int]:
    """Copy into ``net`` every entry of ``state`` whose name and shape match; returns (copied, net's entries)."""
    own = net.state_dict()
    hits = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    with torch.no_grad():
        for k, v in hits.items():
            own[k].copy_(v.to(own[k].dtype))
    return len(hits), len(own)


def param_groups(net: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: decay for weight matrices/kernels, none for biases, norms and other 1-D parameters."""
    decay, no_decay = [], []
    for name, p in net.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 or name.endswith(".bias") or name == "mask_token" else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


class _Smoother:
    """Running means of scalar metrics between two log lines."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.n = 0

    def add(self, values: dict[str, float]) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
        self.n += 1

    def pop(self) -> dict[str, float]:
        out = {k: v / max(self.n, 1) for k, v in self.sums.items()}
        self.sums, self.n = {}, 0
        return out


def forward_context(cfg: TrainConfig, device: torch.device) -> AbstractContextManager:
    """The autocast context of the training forward pass: bf16 on ``device`` with ``cfg.bf16``, else none."""
    if cfg.bf16:
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


def fp32_view(view: View) -> dict[str, torch.Tensor]:
    """The training outputs of a :class:`model.views.View` as float32 (``pts3d``, ``conf``, ``desc``,
    ``desc_conf``), so that the losses run in fp32 whatever the forward precision."""
    return {k: getattr(view, k).float() for k in ("pts3d", "conf", "desc", "desc_conf")}


def _config_dict(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def train(cfg: TrainConfig) -> dict:
    """Run (or resume) training as configured; returns a summary dict (step, pairs seen, last metrics, paths)."""
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {cfg.device!r} requested but CUDA is not available; use --device cpu")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "last.pt"
    log_path = out / "log.jsonl"
    pool = PairPool(cfg.pool)
    eval_pool = PairPool(cfg.eval_pool) if cfg.eval_pool else None
    gen = torch.Generator().manual_seed(cfg.seed + 12345)
    history: list[dict] = []
    step = pairs_seen = 0
    wall_before = 0.0
    if ckpt_path.is_file():
        state = load_train_checkpoint(ckpt_path)
        net = MASt3R(MASt3RConfig.from_dict(state["model_config"]))
        net.load_state_dict(state["model"])
        net = net.to(device).requires_grad_(True).train()
        optimizer = torch.optim.AdamW(param_groups(net, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
        optimizer.load_state_dict(state["optimizer"])
        step, pairs_seen, wall_before = state["step"], state["pairs_seen"], state["wall_s"]
        gen.set_state(state["rng"])
        history = state["history"]
        origin = f"resumed from {ckpt_path} at step {step}"
    else:
        if cfg.init_weights:
            mcfg, sd = read_checkpoint(cfg.init_weights)
            net = MASt3R(mcfg)
            net.load_state_dict({k: v.float() for k, v in sd.items()}, strict=False)
            origin = f"initialised from {cfg.init_weights} (fresh optimizer state)"
        else:
            net = build_trainable(train_preset(cfg.preset), seed=cfg.seed, device="cpu")
            origin = f"new {cfg.preset} network (seed {cfg.seed})"
            if cfg.init_from:
                copied, total = copy_matching(net, _checkpoint_tensors(cfg.init_from))
                origin += f", {copied} of {total} tensors copied from {cfg.init_from} (fresh optimizer state)"
        net = net.to(device).requires_grad_(True).train()
        optimizer = torch.optim.AdamW(param_groups(net, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
    if cfg.amp and device.type == "cuda":
        net.set_autocast(torch.bfloat16)
    with log_path.open("a") as fh:
        fh.write(json.dumps({"event": "start", "origin": origin, "step": step, "config": _config_dict(cfg)}) + "\n")
    bar = None
    if cfg.progress:
        bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", dynamic_ncols=True)
    smooth = _Smoother()
    t_start = time.monotonic()
    t_rate, pairs_rate = t_start, 0
    last: dict[str, float] = {}
    interrupted = False

    def checkpoint() -> None:
        save_train_checkpoint(ckpt_path, net=net, optimizer=optimizer, step=step, pairs_seen=pairs_seen,
                              wall_s=wall_before + time.monotonic() - t_start, rng=gen,
                              train_config=_config_dict(cfg), history=history)

    try:
        while step < cfg.steps:
            if cfg.max_minutes is not None and time.monotonic() - t_start > 60 * cfg.max_minutes:
                break
            if cfg.stop_at is not None and step >= cfg.stop_at:
                break
            if step % 200 == 0 and len(pool) < pool.meta["capacity"]:
                pool.refresh()
            lr = lr_at(step, base_lr=cfg.lr, warmup=cfg.warmup, total=cfg.steps, min_ratio=cfg.min_lr_ratio)
            for g in optimizer.param_groups:
                g["lr"] = lr
            limit = cfg.curriculum.limit(step, cfg.steps)
            idx = select_indices(pool.difficulty, limit, cfg.batch, gen)
            batch = make_batch(pool.batch(idx), pool, augment=cfg.augment, gen=gen, device=device)
            prompt = None
            if cfg.prompt_prob > 0 and float(torch.rand((), generator=gen)) < cfg.prompt_prob:
                prompt = net.new_prompt()  # the zero prompt the app starts from (frozen here)
            with forward_context(cfg, device):
                o1, o2 = net.pair(batch["img1"], batch["img2"], prompt=prompt)
            v1, v2 = fp32_view(o1), fp32_view(o2)
            loss, metrics = regression_loss(v1["pts3d"], v2["pts3d"], v1["conf"], v2["conf"], batch["pts1"],
                                            batch["pts2"], alpha=cfg.alpha, scale_weight=cfg.scale_weight)
            if cfg.desc_weight > 0:
                dl, dm = descriptor_loss(v1["desc"], v2["desc"], v1["desc_conf"], v2["desc_conf"],
                                         batch["corr"].to(device),
                                         n_samples=cfg.desc_samples, temperature=cfg.temperature,
                                         q_weight=cfg.q_weight, gen=gen)
                loss = loss + cfg.desc_weight * dl
                metrics.update(dm)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss at step {step}; lower --lr or check the pool")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip)
            optimizer.step()
            step += 1
            pairs_seen += cfg.batch
            pairs_rate += cfg.batch
            smooth.add({"loss": float(loss.detach()), "gnorm": float(gnorm),
                        **{k: float(v) for k, v in metrics.items()}})
            if step % cfg.log_every == 0 or step == cfg.steps:
                now = time.monotonic()
                rate = pairs_rate / max(now - t_rate, 1e-9)
                row = {"step": step, "pairs": pairs_seen, "wall_s": round(wall_before + now - t_start, 1),
                       "lr": lr, "limit": round(limit, 3), "pairs_per_s": round(rate, 2),
                       **{k: round(v, 5) for k, v in smooth.pop().items()}}
                t_rate, pairs_rate = now, 0
                history.append(row)
                last = row
                with log_path.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
                if bar is not None:
                    bar.set_postfix(loss=f"{row['loss']:.3f}", regr=f"{row['regr']:.3f}",
                                    acc=f"{row.get('acc', float('nan')):.2f}", pps=f"{row['pairs_per_s']:.1f}")
            if eval_pool is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                res = evaluate_pairs(net, eval_pool, n_pairs=cfg.eval_pairs, device=device, match=False)
                row = {"val": True, "step": step, "pairs": pairs_seen,
                       **{k: round(v, 5) for k, v in res.as_dict().items() if isinstance(v, float)}}
                history.append(row)
                with log_path.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
            if step % cfg.ckpt_every == 0:
                checkpoint()
            if bar is not None:
                bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    checkpoint()
    summary = {"step": step, "pairs_seen": pairs_seen, "checkpoint": str(ckpt_path), "log": str(log_path),
               "origin": origin, "last": last, "interrupted": interrupted}
    if interrupted:
        raise KeyboardInterrupt(json.dumps(summary))
    return summary
