"""The network configuration: every size of the MASt3R architecture, as one frozen dataclass.

The defaults are the official ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric`` checkpoint. Widths that the
official code hard-codes (the DPT layer dims, its feature and last dims, the local-feature MLP ratio) are fields
here, so that small presets (tests, the bundled demo network) can shrink them; the official values are the
defaults. Named presets live in :mod:`model.presets`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from model.errors import ConfigError

INF = math.inf

PROMPT_MODES = ("vpt", "t3r")
DEPTH_MODES = ("exp", "square", "linear")
CONF_MODES = ("exp", "sigmoid")
DESC_MODES = ("norm", "linear")
HEAD_TYPES = ("catmlp+dpt",)
DESC_UPSAMPLE = ("shuffle", "bilinear")
DESC_CONF_HEADS = ("shared", "detached")


@dataclass(frozen=True)
class MASt3RConfig:
    """Sizes and output modes of a MASt3R two-view network (``catmlp+dpt`` head, ``pts3d+desc`` output)."""

    patch_size: int = 16
    """Side of a square image patch, in pixels; images must have H and W divisible by it."""
    enc_embed_dim: int = 1024
    """Encoder token width D."""
    enc_depth: int = 24
    """Number of encoder blocks (also the number of visual-prompt layers)."""
    enc_num_heads: int = 16
    """Encoder attention heads; ``enc_embed_dim / enc_num_heads`` must be divisible by 4 (2-D RoPE)."""
    dec_embed_dim: int = 768
    """Decoder token width d (both decoders)."""
    dec_depth: int = 12
    """Number of blocks in each of the two decoders."""
    dec_num_heads: int = 12
    """Decoder attention heads; ``dec_embed_dim / dec_num_heads`` must be divisible by 4."""
    mlp_ratio: float = 4.0
    """Hidden width of the transformer MLPs as a multiple of the token width."""
    norm_eps: float = 1e-6
    """LayerNorm epsilon everywhere (encoder, decoder, final norms)."""
    rope_base: float = 100.0
    """RoPE2D frequency base (``pos_embed='RoPE100'``)."""
    head_type: str = "catmlp+dpt"
    """Downstream head family; only ``catmlp+dpt`` (DPT for xyz+conf, MLP for local descriptors) exists."""
    desc_dim: int = 24
    """Local descriptor dimension (``output_mode='pts3d+desc24'``)."""
    two_confs: bool = True
    """Predict a separate descriptor confidence channel (else ``desc_conf`` is a copy of ``conf``)."""
    depth_mode: tuple[str, float, float] = ("exp", -INF, INF)
    """Point post-processing ``(mode, vmin, vmax)``; bounds must be infinite."""
    conf_mode: tuple[str, float, float] = ("exp", 1.0, INF)
    """Confidence post-processing ``(mode, vmin, vmax)``: ``exp`` gives ``vmin + exp(x)``."""
    desc_conf_mode: tuple[str, float, float] = ("exp", 0.0, INF)
    """Descriptor-confidence post-processing ``(mode, vmin, vmax)``."""
    desc_mode: str = "norm"
    """Descriptor post-processing: ``norm`` (unit L2 norm, no epsilon) or ``linear`` (raw)."""
    dpt_layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)
    """Channel widths of the four DPT reassemble stages (official: fixed 96, 192, 384, 768)."""
    dpt_feature_dim: int = 256
    """Width of the DPT fusion path (official: fixed 256)."""
    dpt_last_dim: int = 128
    """Width of the DPT output head's last hidden conv (official: fixed 128)."""
    dpt_hooks: tuple[int, int, int, int] | None = None
    """Indices into the head's token list (0 = encoder, k = decoder block k); None = ``[0, L/2, 3L/4, L]``."""
    local_mlp_ratio: float = 4.0
    """Hidden width of the local-feature MLP as a multiple of its input width ``enc + dec`` (official 4)."""
    pixel_branch: int = 0
    """Demo-only (never in an official config): channel width of a full-resolution conv branch on the input
    image whose features are fused into the descriptors (:mod:`model.pixel_branch`); 0 = off (official head)."""
    pixel_branch_dpt: bool = False
    """Demo-only, with ``pixel_branch > 0``: also add a 1x1 projection of the branch to the DPT's raw output."""
    desc_upsample: str = "shuffle"
    """How token-level local features reach the pixels: ``shuffle`` (official: the MLP emits ``16 x 16`` values
    per token, pixel-shuffled) or, demo-only with ``pixel_branch > 0``, ``bilinear`` (the MLP emits
    ``pixel_branch`` features per token, upsampled bilinearly; no per-sub-pixel weights, so the descriptors
    cannot encode the position inside a patch)."""
    desc_patch: int = 0
    """Demo-only (0 in every official config): side ``k`` of a linear full-resolution patch path, a ``k x k``
    convolution ``3 -> desc_dim`` on the input image (:class:`model.pixel_branch.PatchDescriptor`, initialised
    from principal components of training patches) whose output is added to the token path's descriptor before
    the L2 norm; 0 = off. Must be odd."""
    desc_token_scale: float = 1.0
    """With ``desc_patch``: factor on the token path's descriptor before it is added to the patch path (chosen
    when the patch path is initialised so that neither drowns the other)."""
    desc_conf_head: str = "shared"
    """Where the descriptor confidence comes from: ``shared`` (official: a channel of the local-feature output,
    sharing its layers with the descriptors) or, demo-only, ``detached`` (a small head on detached copies of the
    local features, so that its loss can never move the descriptors; :class:`model.pixel_branch.DescConfHead`)."""
    refine_radius: int | None = None
    """How the tracker should search this network's descriptors: the refinement half-width
    (``frontend.config.MatchingConfig.radius``) that the network was trained for; None = MASt3R-SLAM's default
    (the official checkpoint). A run's explicit ``frontend.matching.radius`` still wins."""
    refine_dilation_max: int | None = None
    """Likewise the refinement's first dilation (``MatchingConfig.dilation_max``); None = MASt3R-SLAM's."""
    prompt_tokens: int | None = None
    """Prompt tokens per encoder layer this network is tuned with when the run does not say
    (``tuning.n_tokens`` unset); None = the paper's 32 (the official checkpoint: 32 against 768 patch tokens of a
    512x384 image). The demo network keeps the paper's proportion: 2 against its 48 patch tokens at 128x96 (32
    zero tokens, 40 % of its sequence, were measured to double its tracking error, docs/MODEL_CARD.md)."""
    prompt_mode: str = "vpt"
    """How visual prompts enter the encoder: ``vpt`` (paper Eq. 1, prompt i before block i) or ``t3r``
    (Test3R's published code, off by one; kept for comparison)."""

    def __post_init__(self) -> None:
        problems = []
        for name in ("patch_size", "enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth",
                     "dec_num_heads", "desc_dim", "dpt_feature_dim", "dpt_last_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                problems.append(f"{name} must be a positive integer, got {value!r}")
        if problems:
            raise ConfigError("invalid MASt3R config: " + "; ".join(problems))
        for width, heads, what in ((self.enc_embed_dim, self.enc_num_heads, "enc"),
                                   (self.dec_embed_dim, self.dec_num_heads, "dec")):
            if width % heads or (width // heads) % 4:
                problems.append(f"{what}_embed_dim / {what}_num_heads = {width}/{heads} must be an integer "
                                "divisible by 4 (2-D RoPE rotates pairs within the y and x halves)")
        if self.head_type not in HEAD_TYPES:
            problems.append(f"head_type {self.head_type!r} is not supported (only {HEAD_TYPES})")
        if self.patch_size != 16:
            problems.append("the catmlp+dpt head needs patch_size 16 (its DPT upsamples tokens by 16)")
        if len(self.dpt_layer_dims) != 4 or any(int(d) <= 0 for d in self.dpt_layer_dims):
            problems.append(f"dpt_layer_dims must be 4 positive widths, got {self.dpt_layer_dims!r}")
        hooks = self.hooks
        if len(hooks) != 4 or hooks[0] != 0 or any(b <= a for a, b in zip(hooks, hooks[1:], strict=False)) \
                or hooks[-1] > self.dec_depth:
            problems.append(f"dpt_hooks {hooks!r} must be 4 increasing indices starting at 0 and at most dec_depth")
        if self.depth_mode[0] not in DEPTH_MODES or self.depth_mode[1] != -INF or self.depth_mode[2] != INF:
            problems.append(f"depth_mode {self.depth_mode!r} must be (one of {DEPTH_MODES}, -inf, inf)")
        for name in ("conf_mode", "desc_conf_mode"):
            mode = getattr(self, name)
            if len(mode) != 3 or mode[0] not in CONF_MODES:
                problems.append(f"{name} {mode!r} must be (one of {CONF_MODES}, vmin, vmax)")
        if self.desc_mode not in DESC_MODES:
            problems.append(f"desc_mode {self.desc_mode!r} must be one of {DESC_MODES}")
        if self.prompt_mode not in PROMPT_MODES:
            problems.append(f"prompt_mode {self.prompt_mode!r} must be one of {PROMPT_MODES}")
        if not isinstance(self.pixel_branch, int) or isinstance(self.pixel_branch, bool) or self.pixel_branch < 0:
            problems.append(f"pixel_branch must be an integer >= 0 (0 = off), got {self.pixel_branch!r}")
        elif self.pixel_branch_dpt and self.pixel_branch == 0:
            problems.append("pixel_branch_dpt needs pixel_branch > 0 (the branch width)")
        if self.desc_upsample not in DESC_UPSAMPLE:
            problems.append(f"desc_upsample {self.desc_upsample!r} must be one of {DESC_UPSAMPLE}")
        elif self.desc_upsample == "bilinear" and not self.pixel_branch:
            problems.append("desc_upsample 'bilinear' needs pixel_branch > 0 (the branch supplies pixel detail)")
        if not isinstance(self.desc_patch, int) or isinstance(self.desc_patch, bool) or self.desc_patch < 0 \
                or (self.desc_patch and self.desc_patch % 2 == 0):
            problems.append(f"desc_patch must be 0 (off) or an odd kernel side, got {self.desc_patch!r}")
        elif self.desc_patch and not self.pixel_branch:
            problems.append("desc_patch needs pixel_branch > 0 (the patch path travels with the branch's features)")
        if not self.desc_token_scale >= 0:
            problems.append(f"desc_token_scale must be >= 0, got {self.desc_token_scale!r}")
        if self.desc_conf_head not in DESC_CONF_HEADS:
            problems.append(f"desc_conf_head {self.desc_conf_head!r} must be one of {DESC_CONF_HEADS}")
        elif self.desc_conf_head == "detached" and not self.two_confs:
            problems.append("desc_conf_head 'detached' needs two_confs (a separate descriptor confidence)")
        elif self.desc_conf_head == "detached" and not self.pixel_branch:
            problems.append("desc_conf_head 'detached' needs pixel_branch > 0 (it reads the branch's features)")
        for name in ("refine_radius", "refine_dilation_max", "prompt_tokens"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
                problems.append(f"{name} must be None or a positive integer, got {value!r}")
        if self.mlp_ratio <= 0 or self.local_mlp_ratio <= 0 or self.norm_eps <= 0 or self.rope_base <= 0:
            problems.append("mlp_ratio, local_mlp_ratio, norm_eps and rope_base must be positive")
        if problems:
            raise ConfigError("invalid MASt3R config: " + "; ".join(problems))

    @property
    def hooks(self) -> tuple[int, int, int, int]:
        """DPT hook indices into ``[encoder, decoder block 1, ..., decoder block L]``."""
        if self.dpt_hooks is not None:
            return tuple(int(h) for h in self.dpt_hooks)  # type: ignore[return-value]
        depth = self.dec_depth
        return (0, depth * 2 // 4, depth * 3 // 4, depth)

    @property
    def enc_head_dim(self) -> int:
        """Per-head width of encoder attention."""
        return self.enc_embed_dim // self.enc_num_heads

    @property
    def dec_head_dim(self) -> int:
        """Per-head width of decoder attention."""
        return self.dec_embed_dim // self.dec_num_heads

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists, infinities become the strings ``"inf"``/``"-inf"``)."""

        def enc(v: Any) -> Any:
            if isinstance(v, tuple | list):
                return [enc(x) for x in v]
            if isinstance(v, float) and math.isinf(v):
                return "inf" if v > 0 else "-inf"
            return v

        return {k: enc(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MASt3RConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`ConfigError`."""
        if not isinstance(data, dict):
            raise ConfigError(f"a MASt3R config must be a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown MASt3R config keys {unknown}; known keys are {sorted(known)}")

        def dec(v: Any) -> Any:
            if isinstance(v, list):
                return tuple(dec(x) for x in v)
            if v == "inf":
                return INF
            if v == "-inf":
                return -INF
            return v

        try:
            return cls(**{k: dec(v) for k, v in data.items()})
        except TypeError as exc:
            raise ConfigError(f"invalid MASt3R config: {exc}") from exc
