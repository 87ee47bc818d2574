"""Write a random-weight network in the official checkpoint format (``{'model': state_dict, 'args': Namespace}``).

The file has the official file's layout, keys and size (the ViT-L preset is 2.7 GB), so the app, the loaders and
the memory figures treat it exactly as the real ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth``; only the
weights are random (seeded). Write it outside the repository::

    python bench/random_official.py /tmp/vitl_random.pth             # the official ViT-L preset
    python bench/random_official.py /tmp/mid.pth --preset mid
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import model  # noqa: E402
from model.config import MASt3RConfig  # noqa: E402
from model.official_args import config_from_official, parse_model_string  # noqa: E402


def official_model_string(cfg: MASt3RConfig) -> str:
    """The ``args.model`` constructor string the official training code stores for ``cfg``'s trunk."""
    return ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
            "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
            "conf_mode=('exp', 1, inf), "
            f"enc_embed_dim={cfg.enc_embed_dim}, enc_depth={cfg.enc_depth}, enc_num_heads={cfg.enc_num_heads}, "
            f"dec_embed_dim={cfg.dec_embed_dim}, dec_depth={cfg.dec_depth}, dec_num_heads={cfg.dec_num_heads}, "
            "two_confs=True, desc_conf_mode=('exp', 0, inf))")


def write_random_official(path: str | Path, *, preset: str = "official", seed: int = 0) -> Path:
    """Write ``preset`` with seeded random weights to ``path`` in the official ``.pth`` format; returns the path."""
    cfg = model.get_preset(preset)
    if config_from_official(parse_model_string(official_model_string(cfg))) != cfg:
        raise model.ConfigError(f"preset {preset!r} has head widths the official format cannot describe; use "
                                "official, mid or fixture-tiny")
    with torch.device("meta"):
        net = model.MASt3R(cfg)
    net = net.to_empty(device="cpu")
    gen = torch.Generator(device="cpu").manual_seed(seed)
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith("bias"):
                p.zero_()
            elif p.dim() == 1:
                p.fill_(1.0)
            else:
                p.copy_(torch.randn(p.shape, generator=gen) * p[0].numel() ** -0.5)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    args = argparse.Namespace(model=official_model_string(cfg))
    torch.save({"model": net.state_dict(), "args": args, "epoch": 0}, path)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="the .pth file to write (outside the repository)")
    parser.add_argument("--preset", default="official", help="model preset (default: official, the ViT-L)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        out = write_random_official(args.path, preset=args.preset, seed=args.seed)
    except model.ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 2**30:.2f} GiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
