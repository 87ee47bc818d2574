"""The demo-only pixel branch (``MASt3RConfig.pixel_branch``): shapes, flag off = official layout, checkpoints."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

import model
from model.config import MASt3RConfig
from model.errors import CheckpointError, ConfigError, ModelInputError

TINY = MASt3RConfig(enc_embed_dim=32, enc_depth=2, enc_num_heads=2, dec_embed_dim=32, dec_depth=3, dec_num_heads=2,
                    dpt_layer_dims=(8, 8, 8, 8), dpt_feature_dim=8, dpt_last_dim=8, local_mlp_ratio=0.25)
BRANCH_KEYS = ("pixel_stem.", "local_fuse.", "dpt_fuse.")


def _net(cfg: MASt3RConfig, seed: int = 0) -> model.MASt3R:
    torch.manual_seed(seed)
    net = model.MASt3R(cfg)
    with torch.no_grad():  # non-trivial weights everywhere (the default init leaves some biases at zero)
        for p in net.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return net.optimise_layout()


def _images(b: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(3)
    return (torch.rand(b, 3, 32, 48, generator=gen) * 2 - 1, torch.rand(b, 3, 32, 48, generator=gen) * 2 - 1)


def test_shapes_and_modules_only_when_the_flag_is_on():
    img1, img2 = _images()
    off = _net(TINY)
    assert not [k for k in off.state_dict() if k.startswith(BRANCH_KEYS) or ".local_fuse." in k]
    on = _net(replace(TINY, pixel_branch=8, pixel_branch_dpt=True))
    keys = list(on.state_dict())
    assert any(k.startswith("pixel_stem.") for k in keys)
    assert any(".local_fuse." in k for k in keys) and any(".dpt_fuse." in k for k in keys)
    feat = on.encode(img1)
    assert feat.pixels is not None and feat.pixels.shape == (2, 8, 32, 48)
    v1, v2 = on.pair(img1, img2)
    for v in (v1, v2):
        assert v.pts3d.shape == (2, 32, 48, 3) and v.conf.shape == (2, 32, 48)
        assert v.desc.shape == (2, 32, 48, TINY.desc_dim) and v.desc_conf.shape == (2, 32, 48)
        assert torch.allclose(v.desc.norm(dim=-1), torch.ones(2, 32, 48), atol=1e-5)
    assert off.encode(img1).pixels is None


def test_descriptors_see_pixels_but_points_are_the_plain_dpt_at_init():
    """Same trunk weights: the branch changes descriptors, and the zero-initialised DPT fuse changes no point."""
    img1, img2 = _images()
    off = _net(TINY)
    on = model.MASt3R(replace(TINY, pixel_branch=8, pixel_branch_dpt=True))
    missing, unexpected = on.load_state_dict(off.state_dict(), strict=False)
    assert not unexpected and all(k.startswith(BRANCH_KEYS) or "_fuse." in k for k in missing)
    on.optimise_layout()
    a1, a2 = off.pair(img1, img2)
    b1, b2 = on.pair(img1, img2)
    assert torch.equal(a1.pts3d, b1.pts3d) and torch.equal(a2.conf, b2.conf)
    assert not torch.allclose(a1.desc, b1.desc)
    # a local change of the image changes the descriptors near it only through the branch in the same patch
    img1b = img1.clone()
    img1b[:, :, 5, 5] += 0.5
    c1, _ = on.pair(img1b, img2)
    assert not torch.equal(c1.desc[:, 5, 5], b1.desc[:, 5, 5])


def test_flag_off_state_dict_matches_the_official_layout(shared_dir):
    manifest = json.loads((shared_dir / "fixtures" / "mast3r_vitl_manifest.json").read_text())
    cfg = model.get_preset("official")
    assert cfg.pixel_branch == 0 and not cfg.pixel_branch_dpt
    with torch.device("meta"):
        net = model.MASt3R(cfg)
    assert list(net.state_dict()) == [e["key"] for e in manifest["entries"]]


def test_save_load_round_trip(tmp_path):
    img1, img2 = _images()
    net = _net(replace(TINY, pixel_branch=8, pixel_branch_dpt=True))
    with torch.no_grad():
        for head in (net.downstream_head1, net.downstream_head2):
            head.dpt_fuse.proj.weight.normal_(0, 0.1)  # non-zero, so the round trip checks it
    path, meta = model.save_checkpoint(net, tmp_path / "pix.safetensors")
    cfg = json.loads(meta.read_text())["config"]
    assert cfg["pixel_branch"] == 8 and cfg["pixel_branch_dpt"] is True
    back = model.load_checkpoint(path)
    assert back.config == net.config
    a1, a2 = net.pair(img1, img2)
    b1, b2 = back.pair(img1, img2)
    for a, b in ((a1, b1), (a2, b2)):
        for name in ("pts3d", "conf", "desc", "desc_conf"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_old_files_load_and_a_branch_config_without_its_weights_is_refused(tmp_path):
    net = _net(TINY)
    path, meta_path = model.save_checkpoint(net, tmp_path / "old.safetensors")
    meta = json.loads(meta_path.read_text())
    for key in ("pixel_branch", "pixel_branch_dpt"):  # a file written before the flag existed
        meta["config"].pop(key)
    meta_path.write_text(json.dumps(meta))
    assert model.load_checkpoint(path).config == TINY
    meta["config"]["pixel_branch"] = 8
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="missing keys: .*local_fuse"):
        model.load_checkpoint(path)


def test_bundled_demo_weights_still_load():
    from training.cli import DEMO_WEIGHTS

    net = model.load_checkpoint(DEMO_WEIGHTS)
    assert net.config.enc_embed_dim == 192
    if not net.config.pixel_branch:
        assert not [k for k in net.state_dict() if "pixel_stem" in k]


def test_bad_flags_and_features_without_pixels():
    with pytest.raises(ConfigError, match="pixel_branch must be an integer >= 0"):
        replace(TINY, pixel_branch=-1)
    with pytest.raises(ConfigError, match="pixel_branch_dpt needs pixel_branch > 0"):
        replace(TINY, pixel_branch_dpt=True)
    img1, img2 = _images()
    on = _net(replace(TINY, pixel_branch=8))
    f1, f2 = on.encode(img1), on.encode(img2)
    bare = model.Features(tokens=f1.tokens, grid=f1.grid, patch_size=f1.patch_size)
    with pytest.raises(ModelInputError, match="pixel branch"):
        on.decode(bare, f2)
    with pytest.raises(ModelInputError, match="pixels"):
        on.downstream_head1.raw_local([f1.tokens] * (TINY.dec_depth + 1), grid=f1.grid)


def test_features_select_and_stack_carry_pixels():
    img1, img2 = _images(3)
    on = _net(replace(TINY, pixel_branch=8))
    f1, f2 = on.encode(img1), on.encode(img2)
    one = f1.select(1)
    assert one.pixels is not None and torch.equal(one.pixels, f1.pixels[1:2])
    both = model.Features.stack([f1.select(0), f1.select(slice(1, 3))])
    assert torch.equal(both.pixels, f1.pixels)
    with pytest.raises(ModelInputError, match="stack"):
        model.Features.stack([f1, model.Features(tokens=f2.tokens, grid=f2.grid, patch_size=f2.patch_size)])
    a1, _ = on.decode(both, f2)
    b1, _ = on.decode(f1, f2)
    assert torch.allclose(a1.desc, b1.desc, atol=1e-6)


def test_gradients_reach_the_branch_when_training():
    net = _net(replace(TINY, pixel_branch=8, pixel_branch_dpt=True)).requires_grad_(True).train()
    img1, img2 = _images()
    v1, v2 = net.pair(img1, img2)
    (v1.desc[..., 0].sum() + v2.pts3d.sum()).backward()
    assert net.pixel_stem.conv1.weight.grad is not None and net.pixel_stem.conv1.weight.grad.abs().sum() > 0
    assert net.downstream_head2.dpt_fuse.proj.weight.grad.abs().sum() > 0


def test_bilinear_descriptors_cannot_encode_the_position_inside_a_patch():
    """A constant image: the pixel-shuffled head still paints a 16-px pattern, the bilinear one cannot."""
    img = torch.full((1, 3, 64, 96), 0.3)
    shuffle = _net(replace(TINY, pixel_branch=8))
    bilinear = _net(replace(TINY, pixel_branch=8, desc_upsample="bilinear"))
    assert bilinear.downstream_head1.head_local_features.fc2.out_features == 8
    d_s = shuffle.pair(img, img)[0].desc[0]
    d_b = bilinear.pair(img, img)[0].desc[0]
    assert d_b.shape == (64, 96, TINY.desc_dim)
    a, b = (24, 40), (29, 47)  # interior pixels (away from the 9-px stem borders) at other sub-patch positions
    assert not torch.allclose(d_s[a], d_s[b], atol=1e-3)
    assert torch.allclose(d_b[a], d_b[b], atol=1e-5)
    with pytest.raises(ConfigError, match="desc_upsample 'bilinear' needs pixel_branch"):
        replace(TINY, desc_upsample="bilinear")
    with pytest.raises(ConfigError, match="desc_upsample 'nearest' must be one of"):
        replace(TINY, pixel_branch=8, desc_upsample="nearest")


def test_a_tuned_prompt_gets_gradients_through_a_frozen_pixel_branch_network():
    net = _net(replace(TINY, pixel_branch=8, pixel_branch_dpt=True, desc_upsample="bilinear"))
    net.requires_grad_(False)
    img1, img2 = _images()
    prompt = net.new_prompt(4).requires_grad_(True)
    f1, f2 = net.encode(img1, prompt=prompt, prompt_version=1), net.encode(img2, prompt=prompt, prompt_version=1)
    v1, v2 = net.decode(f1, f2)
    pts, conf = net.pointmap1(f1, f2)
    (v1.desc.sum() + v2.pts3d.sum() + pts.sum() + conf.sum()).backward()
    assert prompt.grad is not None and float(prompt.grad.abs().sum()) > 0
