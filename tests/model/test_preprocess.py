"""Preprocessing: resize/crop geometry, intrinsics, normalisation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import model
from geometry.camera import Intrinsics
from model.preprocess import target_geometry


@pytest.mark.parametrize("w, h, out_w, out_h", [
    (640, 480, 512, 384),   # 7-Scenes / TUM: no crop
    (752, 480, 512, 320),   # EuRoC: 512x327 -> 512x320
    (739, 458, 512, 304),   # ETH3D: 512x317 -> 512x304
    (1024, 1024, 512, 384),  # square -> 3/4 height
    (480, 640, 384, 512),   # portrait
    (64, 48, 512, 384),     # upscaling
])
def test_geometry_512(w, h, out_w, out_h):
    (nw, nh), (l, t, r, b) = target_geometry(w, h, size=512)
    assert max(nw, nh) == 512
    assert (r - l, b - t) == (out_w, out_h)


def test_geometry_224():
    (nw, nh), (l, t, r, b) = target_geometry(640, 480, size=224)
    assert (nw, nh) == (299, 224) and (r - l, b - t) == (224, 224)


def test_preprocess_image_and_intrinsics():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(480, 752, 3), dtype=np.uint8)
    k = Intrinsics(fx=458.0, fy=457.0, cx=367.0, cy=248.0, width=752, height=480)
    pre = model.preprocess_image(rgb, intrinsics=k)
    assert pre.img.shape == (1, 3, 320, 512) and pre.rgb.shape == (320, 512, 3)
    assert pre.true_shape == (320, 512) and pre.resized_shape == (327, 512)
    assert pre.img.min() >= -1 and pre.img.max() <= 1
    s = 512 / 752
    left, top = pre.crop_offset
    assert (left, top) == (0, 3)
    ki = pre.intrinsics
    assert ki.width == 512 and ki.height == 320
    assert ki.fx == pytest.approx(458.0 * s) and ki.cx == pytest.approx(367.0 * s - left)
    assert ki.fy == pytest.approx(457.0 * 327 / 480) and ki.cy == pytest.approx(248.0 * 327 / 480 - top)


def test_preprocess_rejects_bad_input():
    with pytest.raises(model.ModelInputError, match="uint8"):
        model.preprocess_image(np.zeros((48, 64, 3), dtype=np.float32))
    with pytest.raises(model.ModelInputError, match="intrinsics are for"):
        model.preprocess_image(np.zeros((48, 64, 3), dtype=np.uint8),
                               intrinsics=Intrinsics(1, 1, 1, 1, width=640, height=480))
    with pytest.raises(model.ModelInputError, match="512 or 224"):
        model.preprocess_image(np.zeros((48, 64, 3), dtype=np.uint8), size=300)
    with pytest.raises(model.ModelInputError, match="too thin"):
        target_geometry(5000, 10)


def test_normalize_matches_fixture_inputs(tiny_dir, ref):
    rgb = cv2.cvtColor(cv2.imread(str(tiny_dir / "img1.png")), cv2.COLOR_BGR2RGB)
    x = model.normalize_rgb(rgb)
    assert torch.equal(x, torch.from_numpy(ref["input_img1"]))


def test_preprocess_keeps_patch_multiple_image():
    rgb = np.random.default_rng(1).integers(0, 256, size=(384, 512, 3), dtype=np.uint8)
    pre = model.preprocess_image(rgb)
    assert np.array_equal(pre.rgb, rgb)


def test_rgb_to_input_is_the_official_normalisation_for_numpy_and_torch():
    import numpy as np
    import torch

    from model.preprocess import normalize_rgb, rgb_to_input

    rgb = np.arange(256 * 3, dtype=np.int64).reshape(16, 16, 3).astype(np.uint8)
    x = rgb_to_input(rgb)
    assert x.shape == (3, 16, 16) and x.dtype == torch.float32 and x.is_contiguous()
    # MASt3R's ToTensor + Normalize(0.5, 0.5), bitwise, for every uint8 value
    official = ((torch.from_numpy(rgb).to(torch.float32) / 255.0 - 0.5) / 0.5).permute(2, 0, 1)
    assert torch.equal(x, official)
    assert torch.equal(x, (torch.from_numpy(rgb).to(torch.float32) / 255.0 * 2.0 - 1.0).permute(2, 0, 1))
    assert torch.equal(normalize_rgb(rgb), x[None])
    # a batch [..., H, W, 3] (the training's pairs [B, 2, H, W, 3]) is converted image by image
    batch = np.stack([np.stack([rgb, rgb[::-1]]), np.stack([rgb[:, ::-1], rgb])])
    xb = rgb_to_input(batch)
    assert xb.shape == (2, 2, 3, 16, 16) and torch.equal(xb[1, 0], rgb_to_input(rgb[:, ::-1].copy()))
    assert torch.equal(normalize_rgb(batch[0]), xb[0])
    assert torch.equal(rgb_to_input(torch.from_numpy(rgb)), x)
    assert rgb_to_input(rgb, dtype=torch.float64).dtype == torch.float64
    with pytest.raises(ValueError, match="uint8"):
        rgb_to_input(rgb.astype(np.float32))
