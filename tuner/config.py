"""Configuration of the online prompt tuner (paper §3.2-3.3, Algorithm 1, Table 4).

Defaults follow the paper where it says something (λ = 0.5, AdamW, lr 1e-4, 32 prompt tokens per encoder layer,
zero initialisation) and state our own choice where it does not (per-pixel reduction, confidence masking, backlog
policy, safety thresholds, the iteration schedule: Table 4's 32 iterations per keyframe were measured on an A100, so
by default an update fills the measured time until the next keyframe, at most 32 iterations; ``schedule="fixed"`` is
the paper's form). ``TuningConfig.paper()`` gives the literal paper behaviour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

TuningMode = Literal["auto", "off", "local", "global", "full"]
"""``off``: never tune; ``local``: Eq. 4 only; ``global``: Eq. 5 only; ``full``: λ·Eq. 4 + (1-λ)·Eq. 5; ``auto``:
``full``, except that the app turns it into ``off`` for a run with the oracle predictor (whose tracker never uses
the prompt, so tuning would only burn CPU). Inside the tuner ``auto`` is ``full``."""

Reduction = Literal["mean", "sum"]
"""How the per-pixel L1 distances of one pointmap pair are reduced: ``sum`` is Eq. 4/5 literally (Σ_z ‖·‖₁);
``mean`` divides by the number of valid pixels, so the loss does not depend on the resolution."""

TunerAutocast = Literal["model", "none", "bfloat16", "float16"]
"""Precision of the tuner's forward passes: ``model`` = the network's own setting (``model.autocast``, the precision
the tracker runs the prompt in); ``none`` = float32; ``bfloat16`` / ``float16`` = ``torch.autocast`` of the encoder
and decoders in that dtype (the heads, the losses and the prompt parameters stay float32)."""

BacklogPolicy = Literal["newest", "fifo"]
"""``newest``: when keyframes arrive faster than tuning, train only on the newest pending keyframe and drop the
others (the prompt follows the camera); ``fifo``: train on every pending keyframe in arrival order, dropping the
oldest once more than ``max_backlog`` are waiting."""


Schedule = Literal["adaptive", "fixed"]
"""Iterations per keyframe update (``tuner.schedule``): ``fixed`` = exactly ``iters_per_keyframe`` (the paper's
form); ``adaptive`` = until a newer keyframe exists or ``keyframe_time_share`` x the measured time between keyframes
is spent, between ``min_iters_per_keyframe`` and ``iters_per_keyframe``."""


TuningTarget = Literal["fused", "ground_truth"]
"""What the predictions are compared with (``tuning.target``): ``fused`` = the paper's self-supervision (local: the
previous keyframe's fused pointmap; global: the other prediction of the new keyframe); ``ground_truth`` = a
diagnostic upper bound on synthetic sequences: the exact pointmaps from the keyframes' ground-truth depth."""


class TunerError(ValueError):
    """Bad tuner input or configuration; the message says what is wrong and what to do."""


@dataclass(frozen=True)
class TuningConfig:
    """Everything that decides what the tuner computes. Pass it down explicitly; there is no global config."""

    mode: TuningMode = "auto"
    """Which consistency losses drive the prompt: auto | off | local | global | full (``auto``: see
    ``TuningMode``; a mode given explicitly always wins)."""
    lam: float = 0.5
    """λ in L_total = λ·L_local + (1-λ)·L_global (Eq. 6). Only used in mode ``full``."""
    lr: float = 1e-4
    """AdamW learning rate."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas (the PyTorch defaults; the paper does not state them)."""
    weight_decay: float = 0.0
    """AdamW decoupled weight decay. 0 (as in Test3R): decay would pull the prompt back towards the zero prompt."""
    n_tokens: int | None = None
    """Prompt tokens per encoder layer of the zero prompt (of the tuner and the tracker alike). None = the network's
    own count (``model.config.MASt3RConfig.prompt_tokens``: the paper's N_p = 32 for the official checkpoint, 2 for
    the demo network, the same share of its much shorter token sequence)."""
    schedule: Schedule = "adaptive"
    """How many iterations one keyframe update runs: ``adaptive`` (default) sizes each update to the measured time
    until the next keyframe (it stops when a newer keyframe exists, or when one more iteration would overrun
    ``keyframe_time_share`` x the mean keyframe interval), so that tuned versions arrive while the tracker runs on a
    small CPU; ``fixed`` runs exactly ``iters_per_keyframe`` (the paper's form, Table 4, measured on an A100;
    Algorithm 1 read literally is ``fixed`` with ``iters_per_keyframe=1``). ``adaptive`` depends on timing, also
    with ``--single-process``: use ``fixed`` for a reproducible run."""
    iters_per_keyframe: int = 32
    """Optimizer iterations triggered by one new keyframe: exactly this many with ``schedule=fixed`` (paper Table
    4: 32), at most this many with ``adaptive``."""
    min_iters_per_keyframe: int = 1
    """``adaptive`` schedule: iterations an update runs whatever the time (at most ``iters_per_keyframe``)."""
    keyframe_time_share: float = 1.0
    """``adaptive`` schedule: an update may take this share of the measured mean time between keyframes (on the
    stream's clock: with ``--single-process`` the tuner's own update time is not counted). 1.0 = the whole interval;
    lower leaves CPU time to the tracker and the backend."""
    duty_cycle: float = 0.3
    """``adaptive`` schedule: the largest share of the time the tuner's updates may take. After an update of d
    seconds the tuner idles d·(1-s)/s seconds (on the stream's clock) before it starts the next one; keyframes that
    arrive meanwhile are not trained on one by one, the next update takes the newest (``backlog newest``). 1.0 = no
    idling (the tuner works back to back: on a 2-core CPU the tracker then ran at 0.62 of ``off``'s frames/s).
    The first update never waits. Ignored by ``fixed`` (the paper's form) and after the end of the stream.
    ``summary.json`` ``workers.tuner.busy_share`` reports the share the updates took (docs/tuning.md)."""
    tune_every: int = 1
    """``adaptive`` schedule: an update starts only once the newest keyframe is this many keyframes after the one
    the previous update trained on (1 = every keyframe may trigger one; 2 = every second keyframe, ...). Ignored by
    ``fixed`` and after the end of the stream."""
    resample_per_iter: bool = True
    """Draw a fresh pair (h1, h2) of earlier keyframes for the global loss at every iteration (True), or once per
    keyframe (False, Algorithm 1 read literally)."""
    reduction: Reduction = "mean"
    """Per-pixel reduction of the L1 distances: ``mean`` over valid pixels (default) or ``sum`` (the paper's Σ_z)."""
    local_min_conf: float = 0.0
    """Local loss (Eq. 4): pixels whose fused confidence is <= this are masked out (they hold no pseudo ground
    truth yet). Non-finite fused points are always masked. Set it to ``-inf`` for the paper's all-pixel loss."""
    global_conf_weighted: bool = False
    """Global loss (Eq. 5): weight each pixel by the smaller of the two predicted confidences (normalised to mean 1,
    detached) instead of weighting all pixels equally (False, the paper)."""
    global_scale_invariant: bool = False
    """Global loss (Eq. 5): compare the two predictions after dividing each by its own mean distance to the camera
    (times their detached mean, so the loss keeps the network's units): no gradient along a common scale, where
    Eq. 5 literally (False, the default and the paper) falls when both predictions shrink together. Measured on the
    demo network it did not help (docs/demo_network_training.md, 2026-12-19): tuned prompts shrank the output with
    either form (single-process demo run: 0.75x literal, 0.73x invariant) and the ATE was not lower, so it is
    opt-in."""
    align_scale: bool = False
    """Local loss: rescale the fused pointmap by the detached median ratio ‖pred‖/‖fused‖ before the L1, so that a
    scale gap between the map and the network is not learned into the prompt. False is the paper."""
    hold_weight: float = 0.0
    """Feature hold (not in the paper): weight of a term that keeps the outputs the tracker matches with, besides
    the pointmaps, near those of the starting prompt (version 0: zeros, or the ``--prompt`` file). For the pair
    (K^(l-1), K^l), both views: the mean over pixels of ``Σ_c (D_c - D0_c)² + (log Q - log Q0)² + (log C - log
    C0)²`` (descriptors D, descriptor confidence Q, point confidence C; ``·0`` = the same pair under the starting
    prompt, one extra forward pass without gradient per keyframe). Its gradient is zero at the starting prompt, so
    it only resists drift; the pointmaps stay free. 0 = off (the paper)."""
    scale_hold_weight: float = 0.0
    """Scale hold (not in the paper): weight of ``(log m - log m0)²`` averaged over both views of the pair (K^(l-1),
    K^l), ``m`` the mean distance ``‖X‖₂`` of a view's pointmap to view 1's camera and ``m0`` the same under the
    starting prompt: the losses cannot be lowered by shrinking the output. 0 = off (the paper)."""
    gate: bool = False
    """Acceptance gate (not in the paper; ``tuner/gate.py``): after an update, publish the new version only if, on
    the newest keyframe pair (K^l as the frame, K^(l-1) as the keyframe, matched as the tracker matches with the
    run's ``frontend`` settings), the tracker's keyframe quantity ``min(match_frac, unique_frac)`` is at least that
    of the current version minus ``gate_tolerance``; else the update is undone (prompt and optimizer state). Two
    extra forward passes and one dense match per update. False = publish every update with an accepted step."""
    gate_tolerance: float = 0.0
    """``gate``: how much lower (absolute, as a fraction of the pixels) the candidate's keyframe quantity may be."""
    backlog: BacklogPolicy = "newest"
    """What to train on when keyframes arrive faster than tuning (see ``BacklogPolicy``)."""
    max_backlog: int = 4
    """Bound on the pending-keyframe queue; older entries beyond it are dropped (counted in the statistics)."""
    max_prompt_norm: float = 1e3
    """Safety: a step that makes the prompt's Frobenius norm exceed this is discarded (last good prompt kept)."""
    max_norm_growth: float = 10.0
    """Safety: a step that grows the prompt norm by more than this factor plus ``max_prompt_norm / 100`` in one
    iteration is discarded as exploding."""
    max_grad_norm: float = math.inf
    """Safety: a step whose prompt gradient norm exceeds this is discarded. Non-finite gradients always are."""
    autocast: TunerAutocast = "model"
    """Precision of the update's forward passes: ``model`` (default) = the same autocast as the tracker's network
    (``model.autocast``, off unless set), so the prompt is tuned in the precision it is used in; ``none`` = float32;
    ``bfloat16`` / ``float16`` = encoder and decoders under ``torch.autocast`` (for a GPU). The prompt parameters,
    their gradients, AdamW state, the heads and the losses stay float32."""
    checkpointing: bool = False
    """Activation checkpointing in the update: recompute every encoder block, decoder block and the DPT head in the
    backward pass instead of keeping their activations (``model.MASt3R.set_checkpointing``). Same gradients, much
    less GPU memory per update (docs/gpu_memory.md), about one more forward pass of time; off by default."""
    target: TuningTarget = "fused"
    """DIAGNOSTIC, never for real use: ``fused`` (default) is the paper's self-supervision; ``ground_truth`` tunes on
    the exact pointmaps from the keyframes' ground-truth depth and intrinsics instead (an upper bound of what the
    prompt can learn with this schedule, to separate the prompt's capacity from the pseudo ground truth). Local
    term: the prediction of K^(l-1) against K^(l-1)'s true pointmap; global term: each of the two predictions of K^l
    against K^l's true pointmap (the mean of the two L1s). Both in the keyframe's camera frame, the frame of its
    fused map, and in the fused map's units: the true pointmap (metres) is multiplied by the detached median ratio
    ‖fused‖/‖true‖ over the pixels both have, so the target keeps the scale the map holds for that keyframe (the
    network's) and only its shape is exact. Masking: every pixel with ground-truth depth (the fused confidence
    mask ``local_min_conf`` and the global weighting options ``global_conf_weighted`` / ``global_scale_invariant``
    do not apply). Needs a sequence with ground-truth depth and intrinsics (synthetic suites, the demo); the app
    refuses others (exit 2)."""
    seed: int = 0
    """Seed of the tuner's own random generator (sampling of h1, h2); runs are reproducible for a given seed."""

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "off", "local", "global", "full"):
            raise TunerError(f"tuning mode must be one of auto|off|local|global|full, got {self.mode!r}")
        if not 0.0 <= self.lam <= 1.0:
            raise TunerError(f"lam must lie in [0, 1], got {self.lam}")
        if not (self.lr > 0.0 and math.isfinite(self.lr)):
            raise TunerError(f"lr must be a positive finite number, got {self.lr}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise TunerError(f"betas must be two numbers in [0, 1), got {self.betas}")
        if self.weight_decay < 0.0:
            raise TunerError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if self.n_tokens is not None and self.n_tokens < 1:
            raise TunerError(f"n_tokens must be >= 1, got {self.n_tokens}")
        if self.iters_per_keyframe < 1:
            raise TunerError(f"iters_per_keyframe must be >= 1, got {self.iters_per_keyframe}")
        if self.schedule not in ("adaptive", "fixed"):
            raise TunerError(f"schedule must be 'adaptive' or 'fixed', got {self.schedule!r}")
        if self.min_iters_per_keyframe < 1:
            raise TunerError(f"min_iters_per_keyframe must be >= 1, got {self.min_iters_per_keyframe}")
        if not (0.0 < self.keyframe_time_share <= 10.0 and math.isfinite(self.keyframe_time_share)):
            raise TunerError(f"keyframe_time_share must lie in (0, 10], got {self.keyframe_time_share}")
        if not (0.0 < self.duty_cycle <= 1.0 and math.isfinite(self.duty_cycle)):
            raise TunerError(f"duty_cycle must lie in (0, 1] (1 = no idling), got {self.duty_cycle}")
        if self.tune_every < 1:
            raise TunerError(f"tune_every must be >= 1, got {self.tune_every}")
        if self.reduction not in ("mean", "sum"):
            raise TunerError(f"reduction must be 'mean' or 'sum', got {self.reduction!r}")
        if self.autocast not in ("model", "none", "bfloat16", "float16"):
            raise TunerError(f"autocast must be one of model|none|bfloat16|float16, got {self.autocast!r}")
        if self.target not in ("fused", "ground_truth"):
            raise TunerError(f"target must be 'fused' or 'ground_truth', got {self.target!r}")
        if self.backlog not in ("newest", "fifo"):
            raise TunerError(f"backlog must be 'newest' or 'fifo', got {self.backlog!r}")
        if self.max_backlog < 1:
            raise TunerError(f"max_backlog must be >= 1, got {self.max_backlog}")
        for name in ("hold_weight", "scale_hold_weight", "gate_tolerance"):
            w = getattr(self, name)
            if not (w >= 0.0 and math.isfinite(w)):
                raise TunerError(f"{name} must be a finite number >= 0, got {w}")
        if not self.max_prompt_norm > 0.0:
            raise TunerError(f"max_prompt_norm must be > 0, got {self.max_prompt_norm}")
        if not self.max_norm_growth > 1.0:
            raise TunerError(f"max_norm_growth must be > 1, got {self.max_norm_growth}")
        if not self.max_grad_norm > 0.0:
            raise TunerError(f"max_grad_norm must be > 0, got {self.max_grad_norm}")

    @property
    def effective_mode(self) -> str:
        """The mode the tuner runs (``auto`` is ``full`` here; the app turns it into ``off`` for oracle runs)."""
        return "full" if self.mode == "auto" else self.mode

    @property
    def uses_local(self) -> bool:
        """True when the local loss (Eq. 4) enters the objective."""
        return self.mode in ("local", "full", "auto")

    @property
    def uses_global(self) -> bool:
        """True when the global loss (Eq. 5) enters the objective."""
        return self.mode in ("global", "full", "auto")

    @property
    def weights(self) -> tuple[float, float]:
        """(w_local, w_global) of the total loss for this mode: (λ, 1-λ) in ``full``, (1, 0) / (0, 1) otherwise."""
        if self.mode in ("full", "auto"):
            return self.lam, 1.0 - self.lam
        if self.mode == "local":
            return 1.0, 0.0
        if self.mode == "global":
            return 0.0, 1.0
        return 0.0, 0.0

    @classmethod
    def paper(cls, **overrides: object) -> TuningConfig:
        """The paper's literal behaviour: Σ_z reduction, all pixels, no confidence weighting, no scale alignment or
        normalisation, no feature or scale hold, no acceptance gate, one (h1, h2) draw per keyframe, a fixed 32
        iterations per keyframe (Table 4), every keyframe, no idling between updates."""
        base = cls(reduction="sum", local_min_conf=-math.inf, global_conf_weighted=False, align_scale=False,
                   resample_per_iter=False, global_scale_invariant=False, schedule="fixed", iters_per_keyframe=32,
                   duty_cycle=1.0, tune_every=1, hold_weight=0.0, scale_hold_weight=0.0, gate=False)
        return replace(base, **overrides)  # type: ignore[arg-type]
