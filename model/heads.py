"""The ``catmlp+dpt`` downstream head and its post-processing.

Per view, the head gets the list ``decout`` of ``L + 1`` token tensors ``[B, N, C]``: index 0 is the encoder
output (after ``enc_norm``), index k the output of decoder block k (the last one after ``dec_norm``).
- DPT on ``decout[hooks]`` -> xyz (3) + confidence logit (1) per pixel.
- Local-feature MLP on ``cat(decout[0], decout[L])`` -> per token ``(desc_dim + two_confs) * 16 * 16`` values,
  pixel-shuffled by 16 (output channel c at pixel (16y+i, 16x+j) is input channel c*256 + i*16 + j).
- Demo-only (``pixel_branch > 0``, :mod:`model.pixel_branch`): the local features are fused with full-resolution
  image features; with ``desc_upsample="bilinear"`` the MLP emits ``pixel_branch`` values per token, upsampled
  bilinearly instead of pixel-shuffled.
Post-processing turns the raw channels into points (camera frame of view 1, metres for the metric checkpoint),
confidences, unit descriptors and descriptor confidences.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.blocks import Mlp
from model.config import MASt3RConfig
from model.dpt import DPT
from model.errors import ModelInputError
from model.pixel_branch import DescConfHead, DPTFuse, LocalFuse


def reg_dense_depth(xyz: Tensor, mode: tuple[str, float, float]) -> Tensor:
    """Raw ``[..., 3]`` -> points: ``unit(xyz) * f(|xyz|)`` with ``f`` = expm1 (exp), square, or identity."""
    kind = mode[0]
    if kind == "linear":
        return xyz
    d = xyz.norm(dim=-1, keepdim=True)
    unit = xyz / d.clamp(min=1e-8)
    if kind == "square":
        return unit * d.square()
    return unit * torch.expm1(d)


def reg_dense_conf(x: Tensor, mode: tuple[str, float, float]) -> Tensor:
    """Raw confidence logits -> ``vmin + exp(x)`` (clipped at ``vmax``) or a sigmoid between the bounds."""
    kind, vmin, vmax = mode
    if kind == "exp":
        return vmin + x.exp().clamp(max=vmax - vmin)
    return (vmax - vmin) * torch.sigmoid(x) + vmin


def postprocess(raw: Tensor, cfg: MASt3RConfig) -> dict[str, Tensor]:
    """``[B, 4 + desc_dim + two_confs, H, W]`` raw channels -> pts3d ``[B,H,W,3]``, conf, desc, desc_conf."""
    fmap = raw.permute(0, 2, 3, 1).contiguous()  # [B, H, W, C]: per-pixel reductions on contiguous rows
    pts3d = reg_dense_depth(fmap[..., 0:3], cfg.depth_mode)
    conf = reg_dense_conf(fmap[..., 3], cfg.conf_mode)
    desc = fmap[..., 4 : 4 + cfg.desc_dim]
    if cfg.desc_mode == "norm":
        desc = desc / desc.norm(dim=-1, keepdim=True)
    desc_conf = reg_dense_conf(fmap[..., 4 + cfg.desc_dim], cfg.desc_conf_mode) if cfg.two_confs else conf.clone()
    return {"pts3d": pts3d, "conf": conf, "desc": desc, "desc_conf": desc_conf}


class CatMLPDPTHead(nn.Module):
    """DPT (xyz + conf) plus a local-feature MLP (descriptors + descriptor confidence), for one view."""

    def __init__(self, cfg: MASt3RConfig) -> None:
        super().__init__()
        self.cfg = cfg
        dd, ed = cfg.dec_embed_dim, cfg.enc_embed_dim
        self.dpt = DPT(token_dims=(ed, dd, dd, dd), layer_dims=tuple(cfg.dpt_layer_dims),
                       feature_dim=cfg.dpt_feature_dim, last_dim=cfg.dpt_last_dim, num_channels=4)
        in_dim = ed + dd
        n_desc = cfg.desc_dim + int(cfg.two_confs)
        bilinear = cfg.desc_upsample == "bilinear"
        out_dim = cfg.pixel_branch if bilinear else n_desc * cfg.patch_size ** 2
        self.head_local_features = Mlp(in_dim, int(cfg.local_mlp_ratio * in_dim), out_dim)
        if cfg.pixel_branch:  # demo-only modules (model.pixel_branch); absent in the official layout
            self.local_fuse = LocalFuse(n_desc, cfg.pixel_branch, n_local=cfg.pixel_branch if bilinear else n_desc)
            if cfg.pixel_branch_dpt:
                self.dpt_fuse = DPTFuse(cfg.pixel_branch)
            if cfg.desc_conf_head == "detached":
                n_patch = cfg.desc_dim + 1 if cfg.desc_patch else 0
                self.desc_conf_head = DescConfHead(n_desc + cfg.pixel_branch + n_patch, cfg.pixel_branch)

    def _check_pixels(self, pixels: Tensor | None) -> None:
        if self.cfg.pixel_branch and pixels is None:
            raise ModelInputError("this network has a pixel branch (pixel_branch > 0): pass the features' "
                                  "pixels (Features.pixels from MASt3R.encode)")

    def raw_dpt(self, decout: list[Tensor], *, grid: tuple[int, int], pixels: Tensor | None = None) -> Tensor:
        """``[B, 4, H, W]`` raw DPT channels (xyz, confidence logit); ``pixels`` = pixel-branch features."""
        hooks = self.cfg.hooks
        raw = self.dpt([decout[h] for h in hooks], grid=grid)
        if self.cfg.pixel_branch_dpt:
            self._check_pixels(pixels)
            raw = self.dpt_fuse(raw, pixels[:, :self.cfg.pixel_branch])
        return raw

    def raw_local(self, decout: list[Tensor], *, grid: tuple[int, int], pixels: Tensor | None = None) -> Tensor:
        """``[B, desc_dim + two_confs, H, W]`` raw local-feature channels; ``pixels`` = pixel-branch features."""
        ht, wt = grid
        feats = self.head_local_features(torch.cat((decout[0], decout[-1]), dim=-1))  # [B, N, C*p*p]
        b = feats.shape[0]
        feats = feats.transpose(1, 2).reshape(b, -1, ht, wt)
        if self.cfg.desc_upsample == "bilinear":
            local = F.interpolate(feats, scale_factor=self.cfg.patch_size, mode="bilinear", align_corners=False)
        else:
            local = F.pixel_shuffle(feats, self.cfg.patch_size)
        cfg = self.cfg
        if not cfg.pixel_branch:
            return local
        self._check_pixels(pixels)
        stem = pixels[:, :cfg.pixel_branch]
        local = self.local_fuse(local, stem)
        desc, qlogit = local[:, :cfg.desc_dim], local[:, cfg.desc_dim:]
        extra: tuple[Tensor, ...] = ()
        if cfg.desc_patch:  # the linear patch path, summed before the norm (model.pixel_branch.PatchDescriptor)
            patch = pixels[:, cfg.pixel_branch:]
            desc = cfg.desc_token_scale * desc + patch
            extra = (patch, patch.norm(dim=1, keepdim=True))
        if cfg.desc_conf_head == "detached":
            qlogit = self.desc_conf_head(local, stem, *extra)
        return torch.cat((desc, qlogit), dim=1)

    def forward(self, decout: list[Tensor], *, grid: tuple[int, int],
                pixels: Tensor | None = None) -> dict[str, Tensor]:
        raw = torch.cat((self.raw_dpt(decout, grid=grid, pixels=pixels),
                         self.raw_local(decout, grid=grid, pixels=pixels)), dim=1)
        return postprocess(raw, self.cfg)
