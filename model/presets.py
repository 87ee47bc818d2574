"""Named network configurations.

- ``official``: ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric`` (ViT-L encoder, two ViT-B decoders,
  688,638,856 parameters). Build it on the ``meta`` device unless you mean to allocate 2.7 GB.
- ``fixture-tiny``: the architecture of ``shared/fixtures/mast3r_tiny`` (official head widths, tiny trunk).
- ``mid``: a mid-size trunk with the official head widths; the official code's speed reference.
- ``test-small``: a few hundred thousand parameters with shrunk DPT/MLP widths, for fast tests.
"""

from __future__ import annotations

from model.config import MASt3RConfig
from model.errors import ConfigError

PRESETS: dict[str, MASt3RConfig] = {
    "official": MASt3RConfig(),
    "fixture-tiny": MASt3RConfig(enc_embed_dim=64, enc_depth=4, enc_num_heads=4,
                                 dec_embed_dim=48, dec_depth=10, dec_num_heads=4),
    "mid": MASt3RConfig(enc_embed_dim=384, enc_depth=12, enc_num_heads=6,
                        dec_embed_dim=256, dec_depth=10, dec_num_heads=4),
    "test-small": MASt3RConfig(enc_embed_dim=64, enc_depth=3, enc_num_heads=4,
                               dec_embed_dim=48, dec_depth=4, dec_num_heads=4,
                               dpt_layer_dims=(8, 16, 24, 32), dpt_feature_dim=32, dpt_last_dim=16,
                               local_mlp_ratio=1.0),
}


def get_preset(name: str) -> MASt3RConfig:
    """The config of a named preset (see the module docstring); unknown names raise :class:`ConfigError`."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}") from None
