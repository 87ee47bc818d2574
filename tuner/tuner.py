"""The tuning component: keyframe store, backlog, AdamW steps on the prompt, safety checks, numbered versions.

It is driven by plain method calls, so the asynchronous worker (``tuner.worker``) and the single-process app share
it: ``add_keyframe`` / ``update_pointmap`` feed it keyframes, ``step`` trains on the next pending keyframe and, when
at least one iteration was accepted, publishes a new ``PromptVersion`` (to ``board`` if one is attached).

Algorithm 1, per new keyframe K^l: iterations of
  forward passes (``tuner.objective``) → L_total → backward to the prompt only → safety checks → AdamW step;
as many as the :class:`tuner.schedule.IterationSchedule` given to the tuner allows (the app's tuner: the config's
``schedule``, by default sized to the time until the next keyframe), else exactly ``iters_per_keyframe`` (the
in-process harnesses, ``tuner.inline`` and ``tuner.tracking_run``, deterministic).
Precision and memory: the forward passes run under the network's own autocast (``tuning.autocast`` ``model``,
the tracker's precision) or the one ``tuning.autocast`` names, and with activation checkpointing when
``tuning.checkpointing`` is set; the prompt parameters stay float32.
Safety (each iteration): a non-finite loss or gradient, a gradient norm above ``max_grad_norm``, or a step that
leaves the prompt non-finite, above ``max_prompt_norm`` or grown by more than ``max_norm_growth`` is discarded: the
prompt and the optimizer state are restored to the last good ones and a warning is issued. The network never
receives gradients (its parameters are frozen; the digest test checks they stay bitwise unchanged).
"""

from __future__ import annotations

import copy
import math
import random
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Protocol

import torch
from torch import Tensor

from frontend.config import FrontendConfig
from tuner.config import TunerError, TuningConfig
from tuner.gate import gate_settings, keyframe_score
from tuner.net import PromptableNet, freeze
from tuner.objective import (
    KeyframeData,
    Sample,
    consistency_losses,
    has_global,
    has_hold,
    has_local,
    hold_reference,
    uses_hold,
)
from tuner.schedule import IterationSchedule
from tuner.swap import PromptBoard, PromptVersion, check_prompt


class KeyframeSource(Protocol):
    """Where the tuner reads keyframes it does not keep itself (e.g. the shared keyframe buffer,
    ``tuner.worker.BufferKeyframes``): the tuner then holds only their ids."""

    def get(self, kf_id: int) -> KeyframeData:
        """Keyframe ``kf_id`` as it is now (image, current fused pointmap and confidence)."""
        ...


class TuningWarning(UserWarning):
    """Issued when a tuning step is discarded by a safety check."""


@dataclass
class StepStats:
    """Statistics of one keyframe update (for the viewer and the run summary). Losses are floats or None when
    the term was not formed; ``*_first`` are measured with the prompt the update started from, ``*_last`` at the
    last accepted iteration."""

    kf_id: int
    """Keyframe K^l that triggered the update."""
    version: int
    """Prompt version after the update (unchanged when nothing was accepted)."""
    published: bool
    """True when a new version was published."""
    iters: int = 0
    """Iterations run."""
    accepted: int = 0
    """Iterations whose step was applied."""
    discarded: int = 0
    """Iterations discarded by a safety check."""
    local_first: float | None = None
    """L_local at the first iteration."""
    global_first: float | None = None
    """L_global at the first iteration."""
    total_first: float | None = None
    """L_total at the first iteration."""
    local_last: float | None = None
    """L_local at the last accepted iteration (before its step)."""
    global_last: float | None = None
    """L_global at the last accepted iteration (before its step)."""
    total_last: float | None = None
    """L_total at the last accepted iteration (before its step)."""
    hold_first: float | None = None
    """Feature hold (unweighted) at the first iteration (None when ``hold_weight`` is 0)."""
    hold_last: float | None = None
    """Feature hold at the last accepted iteration (before its step)."""
    scale_first: float | None = None
    """Scale hold (unweighted) at the first iteration (None when ``scale_hold_weight`` is 0)."""
    scale_last: float | None = None
    """Scale hold at the last accepted iteration (before its step)."""
    gate_current: float | None = None
    """``gate``: the keyframe quantity of the newest pair with the current version (None: gate off or not run)."""
    gate_candidate: float | None = None
    """``gate``: the same with the updated prompt."""
    refused: bool = False
    """``gate``: the update was undone because the candidate scored lower."""
    prompt_norm: float = 0.0
    """Frobenius norm of the prompt after the update."""
    step_time_s: float = 0.0
    """Wall-clock seconds of the whole update."""
    backlog: int = 0
    """Keyframes still pending after this update."""
    dropped: int = 0
    """Pending keyframes dropped by the backlog policy while choosing this one."""
    budget_s: float | None = None
    """Seconds the schedule allowed this update (None: no time limit, e.g. ``schedule=fixed``)."""
    skipped: str = ""
    """Why no iteration ran (e.g. 'first keyframe'), empty otherwise."""
    warnings: list[str] = field(default_factory=list)
    """Safety-check messages of this update."""

    def as_dict(self) -> dict[str, object]:
        """Plain-data form (msgpack / JSON friendly)."""
        return asdict(self)


class PromptTuner:
    """Online prompt tuning for one run (one scene).

    Args:
        net: the frozen network (``PromptableNet``); it is switched to eval mode and its parameters to
            ``requires_grad=False``. In the asynchronous setting this is the tuner process's own copy.
        config: the tuning configuration.
        initial: the starting prompt (e.g. ``prompt_io.load_prompt``); default: the zero prompt of
            ``config.n_tokens`` tokens (version 0). Each accepted update publishes the next version number.
        board: optional in-process ``PromptBoard`` that receives every new version (and the initial one).
        keyframes: optional :class:`KeyframeSource`: keyframes are then read from it whenever a step needs them,
            and the tuner keeps only their ids (``add_keyframe`` registers an id; images and pointmaps are not
            stored). Default: the tuner keeps what ``add_keyframe`` / ``update_pointmap`` give it.
        schedule: optional :class:`tuner.schedule.IterationSchedule` deciding how many iterations each update runs
            (told of every new keyframe, iteration and update); default: exactly ``config.iters_per_keyframe``.
        frontend: the run's frontend settings, which ``config.gate`` matches and scores with (default: the
            frontend defaults).
    """

    def __init__(self, net: PromptableNet, *, config: TuningConfig, initial: PromptVersion | None = None,
                 board: PromptBoard | None = None, keyframes: KeyframeSource | None = None,
                 schedule: IterationSchedule | None = None, frontend: FrontendConfig | None = None) -> None:
        if not isinstance(net, torch.nn.Module):
            raise TunerError(f"the tuner needs the torch network module, got {type(net).__name__}")
        freeze(net)
        self.net = net
        self.config = config
        self._autocast = _autocast_override(net, config)
        if config.checkpointing and not hasattr(net, "set_checkpointing"):
            raise TunerError(f"tuning.checkpointing needs a network with set_checkpointing (model.MASt3R), got "
                             f"{type(net).__name__}")
        zero = net.new_prompt(config.n_tokens)
        if initial is None:
            initial = PromptVersion.snapshot(zero, version=0)
        else:
            check_prompt(initial.prompt, like=zero)
        self._prompt = torch.nn.Parameter(initial.prompt.detach().clone().to(dtype=zero.dtype, device=zero.device))
        self._opt = torch.optim.AdamW([self._prompt], lr=config.lr, betas=config.betas,
                                      weight_decay=config.weight_decay)
        self._rng = random.Random(config.seed)
        self._keyframes: dict[int, KeyframeData] = {}
        self._source = keyframes
        self._order: list[int] = []
        self._pending: deque[int] = deque()
        # Numbering continues from the starting version (0 for the zero prompt, the saved number for a loaded one),
        # so versions stay monotonic for a tracker that already holds the loaded prompt under either number.
        self._latest = PromptVersion.snapshot(self._prompt, version=initial.version)
        self._start = self._prompt.detach().clone()  # the holds' reference prompt (version 0 of this run)
        self._hold_refs: dict[tuple[int, int], dict[str, Tensor]] = {}
        self._gate = gate_settings(frontend, net) if config.gate else None
        self.refused_total = 0
        """Updates undone by the acceptance gate (``config.gate``)."""
        self.board = board
        if board is not None and board.latest() is None:
            board.publish(self._latest)
        self.history: list[StepStats] = []
        """Statistics of every update, in order."""
        self.dropped_total = 0
        """Keyframes dropped by the backlog policy so far."""
        self.schedule = schedule
        """Iterations per update (None: ``config.iters_per_keyframe``, always)."""
        self._last_tuned = -1  # arrival index of the keyframe the last update that ran iterations trained on
        self.newer_keyframe: Callable[[int], bool] | None = None
        """Optional ``(kf_id) -> bool``: a keyframe newer than ``kf_id`` exists even if not registered yet (e.g. the
        shared buffer holds more keyframes than the messages handled so far); the schedule may then end an update."""

    # ----------------------------------------------------------------------------------------------- keyframes
    def add_keyframe(self, *, kf_id: int, image: Tensor | None = None, pts: Tensor | None = None,
                     conf: Tensor | None = None, gt_pts: Tensor | None = None) -> None:
        """Register keyframe ``kf_id`` (ids increase with time) with its image ``[3, H, W]`` in [-1, 1] and, if
        already known, its fused pointmap ``[H, W, 3]`` (own camera frame) and confidence ``[H, W]``. A new id is
        queued for tuning (Algorithm 1 is triggered by every new keyframe); a known id only updates its data.
        ``gt_pts``: its exact pointmap (``tuner.objective.true_pointmap``), for ``tuning.target ground_truth``.
        With a :class:`KeyframeSource` only the id is registered (the arrays stay in the source)."""
        if self._source is not None:
            kf_id = int(kf_id)
            if self._order and kf_id < self._order[-1]:
                raise TunerError(f"keyframe id {kf_id} arrives after {self._order[-1]}; ids must increase")
            if kf_id not in self._order:
                self._order.append(kf_id)
                self._enqueue(kf_id)
            return
        if image is None:
            raise TunerError(f"keyframe {kf_id}: the tuner keeps its own keyframes and needs the image")
        dev = self._prompt.device  # stored where the network runs: no host-to-device copy per iteration
        kf = KeyframeData(kf_id=int(kf_id), image=image.detach().to(dev),
                          pts=None if pts is None else pts.detach().to(dev),
                          conf=None if conf is None else conf.detach().to(dev),
                          gt_pts=None if gt_pts is None else gt_pts.detach().to(dev))
        if self._order and kf.kf_id not in self._keyframes:
            first = self._keyframes[self._order[0]]
            if tuple(first.image.shape) != tuple(kf.image.shape):
                raise TunerError(f"keyframe {kf.kf_id}: image shape {tuple(kf.image.shape)} differs from the run's "
                                 f"{tuple(first.image.shape)}; all keyframes of a run share one resolution")
            if kf.kf_id < self._order[-1]:
                raise TunerError(f"keyframe id {kf.kf_id} arrives after {self._order[-1]}; ids must increase")
        if kf.kf_id not in self._keyframes:
            self._order.append(kf.kf_id)
            self._enqueue(kf.kf_id)
        elif kf.pts is None:  # a re-sent keyframe without a pointmap keeps the fused one it had
            old = self._keyframes[kf.kf_id]
            kf = KeyframeData(kf_id=kf.kf_id, image=kf.image, pts=old.pts, conf=old.conf,
                              gt_pts=kf.gt_pts if kf.gt_pts is not None else old.gt_pts)
        self._keyframes[kf.kf_id] = kf

    def update_pointmap(self, *, kf_id: int, pts: Tensor, conf: Tensor | None = None) -> None:
        """Replace the fused pointmap ``[H, W, 3]`` and confidence ``[H, W]`` of a registered keyframe (nothing to do
        with a :class:`KeyframeSource`: it gives the current map)."""
        if not self._known(kf_id):
            raise TunerError(f"update_pointmap: keyframe {kf_id} is unknown; call add_keyframe first")
        if self._source is not None:
            return
        old = self._keyframes[kf_id]
        dev = self._prompt.device
        self._keyframes[kf_id] = KeyframeData(kf_id=kf_id, image=old.image, pts=pts.detach().to(dev),
                                              conf=None if conf is None else conf.detach().to(dev),
                                              gt_pts=old.gt_pts)

    def keyframe(self, kf_id: int) -> KeyframeData:
        """The data of keyframe ``kf_id`` (stored, or read from the :class:`KeyframeSource` now)."""
        if not self._known(kf_id):
            raise TunerError(f"keyframe {kf_id} is unknown")
        if self._source is not None:
            return self._source.get(kf_id)
        return self._keyframes[kf_id]

    def read_keyframes_from(self, source: KeyframeSource) -> None:
        """From now on read keyframes from ``source`` and keep only their ids (before any keyframe is added)."""
        if self._order:
            raise TunerError("read_keyframes_from: keyframes were already added; set the source first")
        self._source = source

    def _known(self, kf_id: int) -> bool:
        return kf_id in self._keyframes if self._source is None else kf_id in self._order

    @property
    def stored_keyframes(self) -> int:
        """Keyframes whose arrays the tuner holds itself (0 with a :class:`KeyframeSource`)."""
        return len(self._keyframes)

    @property
    def keyframe_ids(self) -> list[int]:
        """Registered keyframe ids in arrival order."""
        return list(self._order)

    def next_pending(self) -> int | None:
        """The keyframe ``step`` would train on next (per the backlog policy), or None."""
        if not self._pending:
            return None
        return self._pending[-1] if self.config.backlog == "newest" else self._pending[0]

    def predecessor(self, kf_id: int) -> int | None:
        """The keyframe registered just before ``kf_id`` (K^(l-1) of K^l), or None for the first."""
        if not self._known(kf_id):
            raise TunerError(f"keyframe {kf_id} is unknown")
        i = self._order.index(kf_id)
        return self._order[i - 1] if i >= 1 else None

    def may_start(self) -> bool:
        """Whether the schedule lets the next update start now (``IterationSchedule.may_start``: the duty cycle's
        idle time and ``tune_every``); always True without a schedule. The caller then waits and asks again; the
        pending keyframes stay queued (``backlog newest``: the newest is trained when it may start)."""
        if self.schedule is None:
            return True
        since = len(self._order) - 1 - self._last_tuned
        return self.schedule.may_start(keyframes_since=since)

    @property
    def backlog(self) -> int:
        """Keyframes waiting for an update."""
        return len(self._pending)

    def _enqueue(self, kf_id: int) -> None:
        if self.schedule is not None:
            self.schedule.note_keyframe()
        self._pending.append(kf_id)
        while len(self._pending) > self.config.max_backlog:
            self._pending.popleft()
            self.dropped_total += 1

    # ----------------------------------------------------------------------------------------------- prompt
    @property
    def latest(self) -> PromptVersion:
        """The last published (good) prompt version."""
        return self._latest

    @property
    def version(self) -> int:
        """Number of the last published version."""
        return self._latest.version

    def sample_for(self, kf_id: int, *, rng: random.Random | None = None) -> Sample:
        """The sample of keyframe ``kf_id``: its predecessor and, when at least two earlier keyframes exist, two
        distinct ones drawn uniformly (with ``rng``, default the tuner's own seeded generator)."""
        if not self._known(kf_id):
            raise TunerError(f"keyframe {kf_id} is unknown")
        i = self._order.index(kf_id)
        prev = self.keyframe(self._order[i - 1]) if i >= 1 else None
        h1 = h2 = None
        if i >= 2:
            a, b = (rng or self._rng).sample(range(i), 2)
            h1, h2 = self.keyframe(self._order[a]), self.keyframe(self._order[b])
        return Sample(cur=self.keyframe(kf_id), prev=prev, h1=h1, h2=h2)

    def _usable(self, sample: Sample) -> bool:
        return (self.config.uses_local and has_local(sample)) or (self.config.uses_global and has_global(sample))

    # ----------------------------------------------------------------------------------------------- tuning
    def step(self) -> StepStats | None:
        """Run the update of the next pending keyframe (backlog policy ``newest``: the newest, dropping the rest;
        ``fifo``: the oldest). Returns its statistics, or None when nothing is pending."""
        if not self._pending:
            return None
        dropped = 0
        if self.config.backlog == "newest":
            kf_id = self._pending.pop()
            dropped = len(self._pending)
            self._pending.clear()
            self.dropped_total += dropped
        else:
            kf_id = self._pending.popleft()
        stats = self.tune_keyframe(kf_id)
        stats.dropped = dropped
        return stats

    def tune_keyframe(self, kf_id: int) -> StepStats:
        """Synchronously run the iterations triggered by keyframe ``kf_id`` (``config.iters_per_keyframe``, or as
        many as the schedule allows) and publish a new version when at least one step was accepted."""
        cfg = self.config
        t0 = time.perf_counter()
        stats = StepStats(kf_id=kf_id, version=self.version, published=False)
        sample = self.sample_for(kf_id)
        if cfg.mode == "off":
            stats.skipped = "mode off"
        elif self._order.index(kf_id) == 0:
            stats.skipped = "first keyframe"
        elif not self._usable(sample):
            stats.skipped = f"no {cfg.effective_mode} term available yet"
        if not stats.skipped:
            sched = self.schedule
            budget = None if sched is None else sched.budget()
            stats.budget_s = None if budget is None else budget.seconds
            saved_opt = copy.deepcopy(self._opt.state_dict()) if self._gate is not None else None
            it = 0
            while True:
                if budget is None:
                    if it >= cfg.iters_per_keyframe:
                        break
                else:
                    assert sched is not None
                    newer = self._order[-1] > kf_id or (self.newer_keyframe is not None and self.newer_keyframe(kf_id))
                    if not sched.continue_update(budget, done=it, elapsed_s=time.perf_counter() - t0,
                                                 newer_keyframe=newer):
                        break
                if it > 0 and cfg.resample_per_iter:
                    sample = self.sample_for(kf_id)
                t_it = time.perf_counter()
                self._iterate(sample, stats)
                if sched is not None:
                    sched.note_iteration(time.perf_counter() - t_it)
                it += 1
            self._last_tuned = self._order.index(kf_id)
            if stats.accepted and self._gate is not None and sample.prev is not None:
                matching, q_conf = self._gate
                with self.network_options():
                    stats.gate_current = keyframe_score(self.net, self._latest.prompt.to(self._prompt), sample.cur,
                                                        sample.prev, matching=matching, q_conf=q_conf)
                    stats.gate_candidate = keyframe_score(self.net, self._prompt, sample.cur, sample.prev,
                                                          matching=matching, q_conf=q_conf)
                if stats.gate_candidate < stats.gate_current - cfg.gate_tolerance:
                    with torch.no_grad():
                        self._prompt.copy_(self._latest.prompt.to(self._prompt))
                    assert saved_opt is not None
                    self._opt.load_state_dict(saved_opt)
                    stats.refused = True
                    self.refused_total += 1
            if stats.accepted and not stats.refused:
                self._latest = PromptVersion.snapshot(
                    self._prompt, version=self._latest.version + 1, kf_id=kf_id,
                    meta={k: v for k, v in (("local", stats.local_last), ("global", stats.global_last),
                                            ("total", stats.total_last)) if v is not None})
                if self.board is not None:
                    self.board.publish(self._latest)
                stats.published = True
        stats.version = self.version
        stats.prompt_norm = self._latest.norm
        stats.step_time_s = time.perf_counter() - t0
        if self.schedule is not None:
            self.schedule.note_update(stats.step_time_s, iterations=stats.iters)
        stats.backlog = self.backlog
        self.history.append(stats)
        return stats

    def _discard(self, stats: StepStats, why: str) -> None:
        msg = f"tuning step discarded at keyframe {stats.kf_id}: {why}; keeping the last good prompt " \
              f"(version {self.version})"
        warnings.warn(msg, TuningWarning, stacklevel=3)
        stats.discarded += 1
        stats.warnings.append(msg)

    @contextmanager
    def network_options(self) -> Iterator[None]:
        """The network set to the update's precision (``tuning.autocast``) and checkpointing
        (``tuning.checkpointing``) for the duration of the block, then restored (the tracker may share it)."""
        net = self.net
        saved_cast = getattr(net, "autocast_dtype", None)
        saved_ckpt = getattr(net, "checkpointing", False)
        if self._autocast is not None:
            net.set_autocast(self._autocast[0])  # type: ignore[attr-defined]
        if self.config.checkpointing:
            net.set_checkpointing(True)  # type: ignore[attr-defined]
        try:
            yield
        finally:
            if self._autocast is not None:
                net.set_autocast(saved_cast)  # type: ignore[attr-defined]
            if self.config.checkpointing:
                net.set_checkpointing(saved_ckpt)  # type: ignore[attr-defined]

    def hold_reference(self, sample: Sample) -> dict[str, Tensor] | None:
        """The holds' reference for ``sample``: the pair (K^(l-1), K^l) under the starting prompt, computed once per
        pair (the last 4 kept); None when no hold is weighted or the sample has no predecessor."""
        if not (uses_hold(self.config) and has_hold(sample)):
            return None
        assert sample.prev is not None
        key = (sample.prev.kf_id, sample.cur.kf_id)
        ref = self._hold_refs.get(key)
        if ref is None:
            with self.network_options():
                ref = hold_reference(self.net, self._start, sample.prev, sample.cur)
            self._hold_refs[key] = ref
            while len(self._hold_refs) > 4:
                self._hold_refs.pop(next(iter(self._hold_refs)))
        return ref

    def _iterate(self, sample: Sample, stats: StepStats) -> None:
        cfg = self.config
        stats.iters += 1
        self._opt.zero_grad(set_to_none=True)
        reference = self.hold_reference(sample)
        with self.network_options():
            terms = consistency_losses(self.net, self._prompt, sample, config=cfg, reference=reference)
            vals = terms.floats()
            if stats.total_first is None:
                stats.local_first, stats.global_first, stats.total_first = (vals["local"], vals["global"],
                                                                            vals["total"])
                stats.hold_first, stats.scale_first = vals["hold"], vals["scale"]
            if any(v is not None and not math.isfinite(v) for v in vals.values()):
                self._discard(stats, f"non-finite loss {vals}")
                return
            terms.total.backward()
        grad = self._prompt.grad
        gnorm = float(grad.norm()) if grad is not None else 0.0
        if grad is None or not math.isfinite(gnorm):
            self._discard(stats, "non-finite prompt gradient")
            return
        if gnorm > cfg.max_grad_norm:
            self._discard(stats, f"prompt gradient norm {gnorm:.3g} above max_grad_norm {cfg.max_grad_norm:.3g}")
            return
        before = self._prompt.detach().clone()
        opt_state = copy.deepcopy(self._opt.state_dict())
        old_norm = float(before.norm())
        self._opt.step()
        new_norm = float(self._prompt.detach().norm())
        bad = None
        if not math.isfinite(new_norm) or not bool(torch.isfinite(self._prompt).all()):
            bad = "the step made the prompt non-finite"
        elif new_norm > cfg.max_prompt_norm:
            bad = f"prompt norm {new_norm:.3g} above max_prompt_norm {cfg.max_prompt_norm:.3g}"
        elif new_norm > cfg.max_norm_growth * old_norm + cfg.max_prompt_norm / 100.0:
            bad = f"prompt norm exploded from {old_norm:.3g} to {new_norm:.3g} in one step"
        if bad is not None:
            with torch.no_grad():
                self._prompt.copy_(before)
            self._opt.load_state_dict(opt_state)
            self._discard(stats, bad)
            return
        stats.accepted += 1
        stats.local_last, stats.global_last, stats.total_last = vals["local"], vals["global"], vals["total"]
        stats.hold_last, stats.scale_last = vals["hold"], vals["scale"]

    # ----------------------------------------------------------------------------------------------- measuring
    @torch.no_grad()
    def measure(self, kf_id: int, *, prompt: Tensor | None = None, h_pairs: list[tuple[int, int]] | None = None,
                ) -> dict[str, float | None]:
        """Consistency losses of keyframe ``kf_id`` without updating anything: L_local against its predecessor's
        fused pointmap and L_global averaged over ``h_pairs`` (keyframe-id pairs; default: every pair of distinct
        earlier keyframes). ``prompt`` defaults to the latest version. Both terms are measured whatever the mode."""
        with self.network_options():
            return self._measure(kf_id, prompt=prompt, h_pairs=h_pairs)

    def _measure(self, kf_id: int, *, prompt: Tensor | None, h_pairs: list[tuple[int, int]] | None,
                 ) -> dict[str, float | None]:
        p = (self._latest.prompt if prompt is None else prompt).to(self._prompt)
        if not self._known(kf_id):
            raise TunerError(f"measure: keyframe {kf_id} is unknown")
        i = self._order.index(kf_id)
        cur = self.keyframe(kf_id)
        prev = self.keyframe(self._order[i - 1]) if i >= 1 else None
        out: dict[str, float | None] = {"local": None, "global": None}
        s = Sample(cur=cur, prev=prev)
        if has_local(s):
            out["local"] = consistency_losses(self.net, p, s, config=self.config, use_local=True,
                                              use_global=False).floats()["local"]
        if h_pairs is None:
            earlier = self._order[:i]
            h_pairs = [(a, b) for j, a in enumerate(earlier) for b in earlier[j + 1:]]
        vals = []
        for a, b in h_pairs:
            s = Sample(cur=cur, h1=self.keyframe(a), h2=self.keyframe(b))
            vals.append(consistency_losses(self.net, p, s, config=self.config, use_local=False,
                                           use_global=True).floats()["global"])
        if vals:
            out["global"] = float(sum(v for v in vals if v is not None) / len(vals))
        return out


def _autocast_override(net: PromptableNet, config: TuningConfig) -> tuple[torch.dtype | None] | None:
    """The autocast the update sets on the network (a 1-tuple), or None to keep the network's own (``model``)."""
    if config.autocast == "model":
        return None
    dtype = {"none": None, "bfloat16": torch.bfloat16, "float16": torch.float16}[config.autocast]
    if not hasattr(net, "set_autocast"):
        if dtype is None:
            return None
        raise TunerError(f"tuning.autocast {config.autocast} needs a network with set_autocast (model.MASt3R), got "
                         f"{type(net).__name__}")
    return (dtype,)
