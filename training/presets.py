"""Network configurations trained by ``online3r-train-demo``.

- ``demo``: the bundled demo network (about 9 M parameters, stored as float16 in ``model/weights/``): ViT encoder
  192 wide x 6 blocks, two decoders 128 wide x 6 blocks, RoPE100, patch 16, a slim DPT (32/64/96/128 -> 32) and a
  slim local-feature MLP; sized so that one pair at 128x96 costs a few tens of milliseconds on one CPU core.
  Its prompt width (``enc_embed_dim``) is 192.
- ``demo-pix``: ``demo`` plus the demo-only full-resolution pixel branch (``pixel_branch=16``,
  :mod:`model.pixel_branch`) fused into the descriptors; ``demo-pix-dpt`` also feeds it to the DPT output;
  ``demo-pixb`` upsamples the token-level local features bilinearly instead of pixel-shuffling them
  (``desc_upsample="bilinear"``); ``demo-pixb32`` is ``demo-pixb`` with a 32-channel branch.
- ``demo-tiny``: a smaller trunk for smoke tests of the training pipeline (``demo-tiny-pix``: with the branch;
  ``demo-tiny-pixb``: with the branch and bilinear local features, as ``demo-pixb``).

These are plain :class:`model.MASt3RConfig` values (the pixel branch is a config flag of the same model code), so
the weights load with :func:`model.load_checkpoint` like any other Online3R checkpoint.
"""

from __future__ import annotations

from dataclasses import replace

from model.config import MASt3RConfig

_DEMO = MASt3RConfig(enc_embed_dim=192, enc_depth=6, enc_num_heads=3,
                     dec_embed_dim=128, dec_depth=6, dec_num_heads=2,
                     dpt_layer_dims=(32, 64, 96, 128), dpt_feature_dim=32, dpt_last_dim=16,
                     local_mlp_ratio=0.5)
_TINY = MASt3RConfig(enc_embed_dim=32, enc_depth=2, enc_num_heads=2,
                     dec_embed_dim=32, dec_depth=3, dec_num_heads=2,
                     dpt_layer_dims=(8, 8, 8, 8), dpt_feature_dim=8, dpt_last_dim=8,
                     local_mlp_ratio=0.25)

TRAIN_PRESETS: dict[str, MASt3RConfig] = {
    "demo": _DEMO,
    "demo-pix": replace(_DEMO, pixel_branch=16),
    "demo-pix-dpt": replace(_DEMO, pixel_branch=16, pixel_branch_dpt=True),
    "demo-pixb": replace(_DEMO, pixel_branch=16, desc_upsample="bilinear"),
    "demo-pixb32": replace(_DEMO, pixel_branch=32, desc_upsample="bilinear"),
    "demo-tiny": _TINY,
    "demo-tiny-pix": replace(_TINY, pixel_branch=8, pixel_branch_dpt=True),
    "demo-tiny-pixb": replace(_TINY, pixel_branch=8, desc_upsample="bilinear"),
}


def train_preset(name: str) -> MASt3RConfig:
    """The config of a training preset; unknown names raise ``ValueError`` listing the known ones."""
    try:
        return TRAIN_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown training preset {name!r}; choose one of {sorted(TRAIN_PRESETS)}") from None
