"""The typed configuration of a training run (tyro turns it into the ``online3r-train-demo train`` options)."""

from __future__ import annotations

from dataclasses import dataclass, field

from training.data import AugmentConfig, CurriculumConfig


@dataclass
class TrainConfig:
    """One training run of the demo network on a precomputed pair pool."""

    pool: str = "runs/pool_train"
    """Folder of the training pair pool (``online3r-train-demo pool``); it may still be growing."""
    out: str = "runs/demo"
    """Run folder: ``last.pt`` (full resumable checkpoint), ``log.jsonl`` (learning curves)."""
    preset: str = "demo"
    """Network preset (``training.presets``); ignored when resuming or starting from ``init_weights``."""
    init_weights: str | None = None
    """Start from these network weights (e.g. the bundled ``model/weights/demo.safetensors``) with a fresh
    optimizer state; ignored when ``out/last.pt`` exists (then the run resumes exactly)."""
    init_from: str | None = None
    """Partial initialisation of a new ``preset`` network: copy every tensor of this checkpoint (``last.pt`` or
    ``.safetensors``) whose name and shape match, keep the fresh initialisation elsewhere (e.g. a changed head);
    fresh optimizer state. Ignored when ``out/last.pt`` exists; not together with ``init_weights``."""
    steps: int = 20000
    """Total optimizer steps of the schedule."""
    batch: int = 16
    """Pairs per step."""
    lr: float = 3e-4
    """Peak learning rate (AdamW)."""
    warmup: int = 200
    """Linear warm-up steps."""
    min_lr_ratio: float = 0.1
    """Cosine floor as a fraction of the peak learning rate."""
    weight_decay: float = 0.05
    """AdamW weight decay (not applied to biases, norms and 1-D parameters)."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    clip: float = 1.0
    """Gradient-norm clipping threshold."""
    alpha: float = 0.2
    """Weight of ``-log C`` in the confidence-aware regression loss."""
    scale_weight: float = 0.1
    """Weight of the log mean-distance term that keeps the prediction near metric scale."""
    desc_weight: float = 1.0
    """Weight of the descriptor (InfoNCE + descriptor-confidence) loss; 0 trains pointmaps only."""
    q_weight: float = 1.0
    """Weight of the descriptor-confidence loss inside the descriptor loss. Its gradient reaches the layers that
    the descriptors share with ``Q``; on a 2-pair overfit probe it collapsed fresh descriptors to a constant
    (InfoNCE stuck at chance), while InfoNCE alone learned at once. 0 trains the descriptors alone."""
    desc_samples: int = 256
    """Correspondences sampled per pair for InfoNCE."""
    temperature: float = 0.07
    """InfoNCE temperature."""
    prompt_prob: float = 0.0
    """Fraction of the steps whose pairs run with the network's zero visual prompt (``MASt3R.new_prompt()``: the
    network's own token count per encoder layer, 32 unless its config says otherwise; not trained here). The app
    always runs the network with its prompt, starting from zero; a small network trained without it loses accuracy
    when 32 zero tokens join its 48 patch tokens (the demo sequence: 5.3 % ATE without, 9.5 % with), which is why the
    demo network's config asks for 2 (``MASt3RConfig.prompt_tokens``)."""
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    """Baseline curriculum."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Augmentations."""
    seed: int = 0
    """Seed of initialisation and batch sampling (runs are reproducible for a fixed thread count)."""
    device: str = "cpu"
    """Torch device (``cpu``, ``cuda``, ``cuda:0``)."""
    threads: int = 1
    """CPU threads for torch (keep 1 on a shared machine)."""
    amp: bool = False
    """bf16 autocast for the trunk on CUDA (heads stay fp32)."""
    bf16: bool = False
    """bf16 autocast of the whole forward pass (trunk, heads, pixel branch) on the CPU or CUDA; weights, optimizer
    state and checkpoints stay fp32 and the losses are computed in fp32 from the outputs cast back. Measured on
    this project's 2-core Xeon (AMX), ``demo-pixb``, batch 8, 1 thread, side by side: 6.59 against 6.54 pairs/s
    in fp32 on a quiet machine, 3.12 against 3.00 under load (matrix products and convolutions are under 40 % of
    a step; the rest are small operations that bf16 does not speed up), so it is off by default."""
    ckpt_every: int = 200
    """Write ``last.pt`` every this many steps (and at the end or on Ctrl-C)."""
    log_every: int = 20
    """Append smoothed training metrics to ``log.jsonl`` every this many steps."""
    eval_pool: str | None = None
    """Optional held-out pool for periodic validation (regression error, descriptor accuracy, rotation error)."""
    eval_every: int = 500
    """Validation period in steps (with ``eval_pool``)."""
    eval_pairs: int = 32
    """Validation pairs per evaluation."""
    max_minutes: float | None = None
    """Stop cleanly (checkpoint written) after this much wall time in this process."""
    stop_at: int | None = None
    """Stop cleanly (checkpoint written) once this step is reached, without changing the schedule; run the same
    command again without it to continue."""
    progress: bool = True
    """Show a progress bar with loss and pairs/s."""

    def __post_init__(self) -> None:
        problems = []
        if self.steps <= 0 or self.batch <= 0:
            problems.append("steps and batch must be positive")
        if self.lr <= 0 or self.warmup < 0:
            problems.append("lr must be positive and warmup >= 0")
        if self.alpha <= 0:
            problems.append("alpha must be positive")
        if self.threads <= 0:
            problems.append("threads must be positive")
        if not 0.0 <= self.prompt_prob <= 1.0:
            problems.append(f"prompt_prob must lie in [0, 1], got {self.prompt_prob}")
        if self.desc_weight < 0 or self.desc_samples <= 0 or self.temperature <= 0 or self.q_weight < 0:
            problems.append("desc_weight >= 0, q_weight >= 0, desc_samples > 0 and temperature > 0 are required")
        if self.amp and self.bf16:
            problems.append("give at most one of amp (trunk-only, CUDA) and bf16 (whole forward)")
        if self.init_from and self.init_weights:
            problems.append("give at most one of init_weights and init_from")
        if problems:
            raise ValueError("invalid training config: " + "; ".join(problems))
