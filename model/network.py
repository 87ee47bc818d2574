"""``MASt3R``: the frozen two-view network with visual prompts, and its inference API.

- :meth:`MASt3R.pair` runs a batch of image pairs end to end.
- :meth:`MASt3R.encode` / :meth:`MASt3R.decode` split the work: encode each frame once, decode any pair from
  the cached :class:`~model.views.Features` (as MASt3R-SLAM caches encoder tokens per frame).
- :meth:`MASt3R.pointmap1` decodes only view 1's points and confidence (no head 2, no descriptor MLP), the cheap
  path for test-time prompt tuning.

Images are ``[B, 3, H, W]`` floats in ``[-1, 1]`` with H and W multiples of 16; the two views may differ in
shape (landscape/portrait). Every network parameter is frozen (``requires_grad=False``); gradients reach only a
prompt that requires them. Without any gradient-requiring input the work runs under ``torch.inference_mode``, so
its outputs are inference tensors (``.clone()`` them to use them in autograd later).
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from functools import partial

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from model.blocks import DecoderBlock, EncoderBlock
from model.config import MASt3RConfig
from model.decoder import decode_tokens
from model.encoder import PatchEmbed, encode_tokens
from model.errors import ModelInputError
from model.heads import CatMLPDPTHead, reg_dense_conf, reg_dense_depth
from model.pixel_branch import PatchDescriptor, PixelStem
from model.prompts import check_prompt, prompt_tag, zeros_prompt
from model.views import Features, View


class MASt3R(nn.Module):
    """The MASt3R ``catmlp+dpt`` network (official state-dict layout) built from a :class:`MASt3RConfig`."""

    def __init__(self, config: MASt3RConfig) -> None:
        super().__init__()
        cfg = self.config = config
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.dec_embed_dim))  # CroCo leftover, unused
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.enc_embed_dim)
        self.enc_blocks = nn.ModuleList(
            EncoderBlock(cfg.enc_embed_dim, cfg.enc_num_heads, mlp_ratio=cfg.mlp_ratio, eps=cfg.norm_eps)
            for _ in range(cfg.enc_depth))
        self.enc_norm = nn.LayerNorm(cfg.enc_embed_dim, eps=cfg.norm_eps)
        self.decoder_embed = nn.Linear(cfg.enc_embed_dim, cfg.dec_embed_dim)
        self.dec_blocks = nn.ModuleList(
            DecoderBlock(cfg.dec_embed_dim, cfg.dec_num_heads, mlp_ratio=cfg.mlp_ratio, eps=cfg.norm_eps)
            for _ in range(cfg.dec_depth))
        self.dec_norm = nn.LayerNorm(cfg.dec_embed_dim, eps=cfg.norm_eps)
        self.dec_blocks2 = nn.ModuleList(  # registered after dec_norm, as in the official state dict
            DecoderBlock(cfg.dec_embed_dim, cfg.dec_num_heads, mlp_ratio=cfg.mlp_ratio, eps=cfg.norm_eps)
            for _ in range(cfg.dec_depth))
        self.downstream_head1 = CatMLPDPTHead(cfg)
        self.downstream_head2 = CatMLPDPTHead(cfg)
        if cfg.pixel_branch:  # demo-only full-resolution conv branch (model.pixel_branch); off = official layout
            self.pixel_stem = PixelStem(cfg.pixel_branch)
        if cfg.desc_patch:  # demo-only linear patch descriptor path (model.pixel_branch.PatchDescriptor)
            self.patch_desc = PatchDescriptor(cfg.desc_dim, cfg.desc_patch)
        self.autocast_dtype: torch.dtype | None = None
        self.checkpointing = False
        """Activation checkpointing of every encoder block, decoder block and DPT head when autograd records
        (``set_checkpointing``); inference is unchanged."""
        self.requires_grad_(False)
        self.eval()
        self.optimise_layout()

    def optimise_layout(self) -> MASt3R:
        """Store the DPT conv weights channels-last (call again after replacing parameters). Returns self."""
        for head in (self.downstream_head1, self.downstream_head2):
            head.dpt.to(memory_format=torch.channels_last)
            if self.config.pixel_branch:
                head.local_fuse.to(memory_format=torch.channels_last)
        if self.config.pixel_branch:
            self.pixel_stem.to(memory_format=torch.channels_last)
        return self

    # ------------------------------------------------------------------ properties and settings
    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        return self.patch_embed.proj.weight.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the parameters."""
        return self.patch_embed.proj.weight.dtype

    def set_autocast(self, dtype: torch.dtype | None) -> MASt3R:
        """Run encoder and decoders under autocast in ``dtype`` (bf16/fp16, for CUDA); heads stay in the
        parameter dtype as the official code does. ``None`` turns it off. Returns ``self``."""
        if dtype not in (None, torch.bfloat16, torch.float16):
            raise ModelInputError(f"autocast dtype must be torch.bfloat16, torch.float16 or None, got {dtype}")
        self.autocast_dtype = dtype
        return self

    def set_checkpointing(self, on: bool) -> MASt3R:
        """Recompute each encoder block, decoder block and the DPT head in the backward pass instead of keeping
        their activations (``torch.utils.checkpoint``, non-reentrant), whenever autograd records (prompt tuning).
        Same gradients, less memory, about one more forward pass per backward. Returns ``self``."""
        self.checkpointing = bool(on)
        return self

    def compile_stages(self, **compile_kwargs: object) -> MASt3R:
        """Wrap the encoder, decoder and head stages in ``torch.compile`` (Inductor with weight freezing for
        inference graphs, which prepacks the convolution weights). The first call per input shape compiles
        (tens of seconds). ``compile_kwargs`` go to ``torch.compile``. Returns self."""
        kwargs: dict = {"options": {"freezing": True}, **compile_kwargs}
        self._encode_tokens = torch.compile(self._encode_tokens, **kwargs)  # type: ignore[method-assign]
        self._decode_tokens = torch.compile(self._decode_tokens, **kwargs)  # type: ignore[method-assign]
        for head in (self.downstream_head1, self.downstream_head2):
            head.forward = torch.compile(head.forward, **kwargs)  # type: ignore[method-assign]
            head.raw_dpt = torch.compile(head.raw_dpt, **kwargs)  # type: ignore[method-assign]
        return self

    def new_prompt(self, n_tokens: int | None = None) -> Tensor:
        """A zero prompt ``[enc_depth, n_tokens, enc_embed_dim]`` on the network's device and dtype; ``n_tokens``
        None = the network's own count (``MASt3RConfig.prompt_tokens``, else the paper's 32)."""
        cfg = self.config
        if n_tokens is None:
            n_tokens = cfg.prompt_tokens if cfg.prompt_tokens is not None else 32
        return zeros_prompt(n_layers=cfg.enc_depth, n_tokens=n_tokens, dim=cfg.enc_embed_dim, device=self.device,
                            dtype=self.dtype)

    # ------------------------------------------------------------------ public inference API
    def encode(self, img: Tensor, *, prompt: Tensor | None = None, prompt_version: int | None = None) -> Features:
        """Encode images ``[B, 3, H, W]`` (in ``[-1, 1]``) into cached features.

        Args:
            img: images, H and W multiples of the patch size.
            prompt: optional visual prompt ``[enc_depth, P, enc_embed_dim]`` shared by the batch.
            prompt_version: an id of the prompt's version, stored in the features so that features made by
                different prompt versions are never paired by mistake.
        """
        self._check_images(img, "img")
        if prompt is not None:
            check_prompt(prompt, n_layers=self.config.enc_depth, dim=self.config.enc_embed_dim, device=self.device)
        ps = self.config.patch_size
        img = img.to(self.dtype)
        with self._grad_context(prompt), self._autocast():
            tokens = self._encode_tokens(img, prompt)
        pixels = None
        if self.config.pixel_branch:
            with self._grad_context(prompt), self._no_autocast():  # plain tensors when a prompt is tuned
                x = img.contiguous(memory_format=torch.channels_last)
                pixels = self.pixel_stem(x)
                if self.config.desc_patch:
                    pixels = torch.cat((pixels, self.patch_desc(x)), dim=1)
        return Features(tokens=tokens, grid=(img.shape[-2] // ps, img.shape[-1] // ps), patch_size=ps,
                        prompt=prompt_tag(prompt, prompt_version), pixels=pixels)

    def decode(self, feat1: Features, feat2: Features) -> tuple[View, View]:
        """Decode pairs (view 1 = ``feat1``, view 2 = ``feat2``, matched by batch index) into two views.

        Returns ``(view1, view2)``; ``view2.pts3d`` are view 2's pixels in view 1's camera frame.
        """
        dec1, dec2 = self._decode(feat1, feat2)
        head_dtype = self.downstream_head1.dpt.head[0].weight.dtype
        with self._grad_context(None, feat1.tokens, feat2.tokens), self._no_autocast():
            r1 = self.downstream_head1([t.to(head_dtype) for t in dec1], grid=feat1.grid, pixels=feat1.pixels)
            r2 = self.downstream_head2([t.to(head_dtype) for t in dec2], grid=feat2.grid, pixels=feat2.pixels)
        return View(**r1), View(**r2)

    def pointmap1(self, feat1: Features, feat2: Features) -> tuple[Tensor, Tensor]:
        """Only view 1's ``pts3d [B, H, W, 3]`` and ``conf [B, H, W]`` of the pairs (feat1, feat2).

        Skips head 2 and the descriptor MLP (the test-time-tuning loss needs nothing else).
        """
        dec1, _ = self._decode(feat1, feat2)
        head = self.downstream_head1
        head_dtype = head.dpt.head[0].weight.dtype
        with self._grad_context(None, feat1.tokens, feat2.tokens), self._no_autocast():
            raw_dpt = head.raw_dpt
            if self.checkpointing and torch.is_grad_enabled():
                raw_dpt = partial(checkpoint, head.raw_dpt, use_reentrant=False)
            raw = raw_dpt([t.to(head_dtype) for t in dec1], grid=feat1.grid, pixels=feat1.pixels).permute(0, 2, 3, 1)
            return reg_dense_depth(raw[..., :3], self.config.depth_mode), reg_dense_conf(raw[..., 3],
                                                                                           self.config.conf_mode)

    def pair(self, img1: Tensor, img2: Tensor, *, prompt: Tensor | None = None,
             prompt_version: int | None = None) -> tuple[View, View]:
        """Run pairs ``(img1[b], img2[b])`` end to end; both ``[B, 3, H_i, W_i]`` in ``[-1, 1]``.

        Views of equal shape are encoded as one batch. Returns ``(view1, view2)`` as :meth:`decode`.
        """
        self._check_images(img1, "img1")
        self._check_images(img2, "img2")
        if img1.shape[0] != img2.shape[0]:
            raise ModelInputError(f"img1 and img2 must have the same batch size, got {img1.shape[0]} and "
                                  f"{img2.shape[0]}")
        if img1.shape == img2.shape:
            both = self.encode(torch.cat((img1, img2)), prompt=prompt, prompt_version=prompt_version)
            b = img1.shape[0]
            feat1, feat2 = both.select(slice(0, b)), both.select(slice(b, 2 * b))
        else:
            feat1 = self.encode(img1, prompt=prompt, prompt_version=prompt_version)
            feat2 = self.encode(img2, prompt=prompt, prompt_version=prompt_version)
        return self.decode(feat1, feat2)

    # ------------------------------------------------------------------ internals
    def _encode_tokens(self, img: Tensor, prompt: Tensor | None) -> Tensor:
        return encode_tokens(img, patch_embed=self.patch_embed, blocks=self._maybe_checkpointed(self.enc_blocks),
                             norm=self.enc_norm, cfg=self.config, prompt=prompt)

    def _decode_tokens(self, t1: Tensor, t2: Tensor, grid1: tuple[int, int],
                       grid2: tuple[int, int]) -> tuple[list[Tensor], list[Tensor]]:
        return decode_tokens(t1, t2, grid1=grid1, grid2=grid2, embed=self.decoder_embed,
                             blocks1=self._maybe_checkpointed(self.dec_blocks),
                             blocks2=self._maybe_checkpointed(self.dec_blocks2), norm=self.dec_norm, cfg=self.config)

    def _maybe_checkpointed(self, blocks: nn.ModuleList) -> list[Callable[..., Tensor]] | nn.ModuleList:
        """``blocks`` as they are, or each wrapped in a non-reentrant checkpoint while autograd records."""
        if not (self.checkpointing and torch.is_grad_enabled()):
            return blocks
        return [partial(checkpoint, block, use_reentrant=False) for block in blocks]

    def _decode(self, feat1: Features, feat2: Features) -> tuple[list[Tensor], list[Tensor]]:
        for name, f in (("feat1", feat1), ("feat2", feat2)):
            if not isinstance(f, Features):
                raise ModelInputError(f"{name} must be model.Features from net.encode(), got {type(f).__name__}")
            if f.patch_size != self.config.patch_size or f.tokens.shape[-1] != self.config.enc_embed_dim:
                raise ModelInputError(f"{name} was made by a different network (patch {f.patch_size}, width "
                                      f"{f.tokens.shape[-1]}); re-encode the image with this network")
        if feat1.prompt != feat2.prompt:
            raise ModelInputError(f"feat1 and feat2 were encoded with different prompts ({feat1.prompt} vs "
                                  f"{feat2.prompt}); re-encode both with the same prompt version")
        if self.config.pixel_branch and (feat1.pixels is None or feat2.pixels is None):
            raise ModelInputError("this network has a pixel branch: decode features made by its own encode()")
        if len(feat1) != len(feat2):
            raise ModelInputError(f"feat1 and feat2 must have the same batch size, got {len(feat1)} and "
                                  f"{len(feat2)}")
        with self._grad_context(None, feat1.tokens, feat2.tokens), self._autocast():
            return self._decode_tokens(feat1.tokens, feat2.tokens, feat1.grid, feat2.grid)

    def _autocast(self) -> AbstractContextManager:
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.autocast_dtype)

    def _no_autocast(self) -> AbstractContextManager:
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, enabled=False)

    def _grad_context(self, prompt: Tensor | None, *inputs: Tensor) -> AbstractContextManager:
        """Plain autograd when something needs a gradient, else ``torch.inference_mode``."""
        if torch.is_grad_enabled():
            if prompt is not None and prompt.requires_grad:
                return nullcontext()
            if any(t.requires_grad for t in inputs) or any(p.requires_grad for p in self.parameters()):
                return nullcontext()
        return torch.inference_mode()

    def _check_images(self, img: Tensor, name: str) -> None:
        ps = self.config.patch_size
        if not isinstance(img, Tensor):
            raise ModelInputError(f"{name} must be a torch.Tensor [B, 3, H, W], got {type(img).__name__}")
        if img.dim() != 4 or img.shape[1] != 3 or img.shape[0] == 0:
            raise ModelInputError(f"{name} must have shape [B, 3, H, W] with B >= 1, got {list(img.shape)}")
        h, w = img.shape[-2:]
        if h == 0 or w == 0 or h % ps or w % ps:
            raise ModelInputError(f"{name} is {h}x{w} (HxW); both sides must be positive multiples of {ps}: "
                                  "preprocess it with model.preprocess_image")
        if not img.is_floating_point():
            raise ModelInputError(f"{name} must be a float tensor in [-1, 1], got {img.dtype}; see "
                                  "model.preprocess_image")
        if img.device.type != self.device.type:
            raise ModelInputError(f"{name} is on {img.device} but the network is on {self.device}")
