"""Image preprocessing for the network: resize, centre-crop to patch multiples, normalise, adjust intrinsics.

Follows dust3r's ``load_images`` / MASt3R-SLAM's ``resize_img``:
- size 512: resize so the long side is 512 (each side ``round(side * 512 / long)``; Lanczos when shrinking,
  bicubic otherwise), then centre-crop each side to the largest multiple of 16 (a square result is cropped to
  height 3/4 of its width unless ``square_ok``).
- size 224: resize so the long side is ``round(224 * aspect)`` (the short side ~224), then centre-crop a square.
- normalise RGB uint8 to ``(x / 255 - 0.5) / 0.5`` in ``[-1, 1]``, ``[1, 3, H, W]``.

Intrinsics follow the same resize and the *actual* integer crop offset (MASt3R-SLAM uses the float half-crop,
which is 0.5 px off for odd sizes). Resampling uses OpenCV, so pixels may differ from PIL's by rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from geometry.camera import Intrinsics
from model.errors import ModelInputError


@dataclass(frozen=True)
class PreprocessedImage:
    """One image ready for the network, with the geometry of how it was made."""

    img: Tensor
    """``[1, 3, H, W]`` float32 in ``[-1, 1]``."""
    rgb: np.ndarray
    """``[H, W, 3]`` uint8 resized and cropped image."""
    true_shape: tuple[int, int]
    """``(H, W)`` after cropping, in pixels."""
    resized_shape: tuple[int, int]
    """``(H, W)`` after resizing, before cropping."""
    crop_offset: tuple[int, int]
    """``(left, top)`` of the crop window in the resized image, in pixels."""
    intrinsics: Intrinsics | None
    """Intrinsics of the output image, or None when none were given."""


def rgb_to_input(rgb: np.ndarray | Tensor, *, dtype: torch.dtype = torch.float32) -> Tensor:
    """The network input ``[..., 3, H, W]`` in ``[-1, 1]`` (``x/127.5 - 1``) of RGB uint8 images ``[..., H, W, 3]``
    at network size (one image ``[H, W, 3]`` gives ``[3, H, W]``; a numpy array or a torch tensor, on any device;
    copied). In float32 it equals MASt3R's ``ToTensor`` + ``Normalize(0.5, 0.5)`` for every uint8 value. The one
    conversion of the project (:func:`normalize_rgb`, the tracker, the backend, the tuner and the training use it),
    so that they all feed the network the same image."""
    t = torch.from_numpy(np.array(rgb, copy=True)) if isinstance(rgb, np.ndarray) else rgb
    if not isinstance(t, Tensor) or t.dtype != torch.uint8 or t.dim() < 3 or t.shape[-1] != 3:
        raise ModelInputError(f"expected an RGB uint8 image [H, W, 3] (or a batch [..., H, W, 3]), got "
                              f"{getattr(rgb, 'dtype', type(rgb))} {tuple(getattr(rgb, 'shape', ()))}")
    return (t.to(dtype) / 127.5 - 1.0).movedim(-1, -3).contiguous()


def normalize_rgb(rgb: np.ndarray) -> Tensor:
    """RGB uint8 ``[H, W, 3]`` (or ``[B, H, W, 3]``) numpy -> float32 ``[B, 3, H, W]`` in ``[-1, 1]``
    (:func:`rgb_to_input` with a batch dimension)."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim not in (3, 4) or rgb.shape[-1] != 3:
        raise ModelInputError(f"expected an RGB uint8 array [H, W, 3], got {getattr(rgb, 'dtype', type(rgb))} "
                              f"{getattr(rgb, 'shape', '')}")
    return rgb_to_input(rgb if rgb.ndim == 4 else rgb[None])


def target_geometry(width: int, height: int, *, size: int = 512, patch_size: int = 16,
                    square_ok: bool = False) -> tuple[tuple[int, int], tuple[int, int, int, int]]:
    """The resize ``(W', H')`` and crop box ``(left, top, right, bottom)`` for an image of ``width x height``."""
    if width <= 0 or height <= 0:
        raise ModelInputError(f"image must have positive size, got {width}x{height}")
    if size not in (224, 512):
        raise ModelInputError(f"size must be 512 or 224, got {size}")
    long_side = max(width, height)
    # 224 mode: the long edge becomes round(224 * aspect), so the short side lands on ~224 (dust3r's rule).
    target = round(224 * max(width / height, height / width)) if size == 224 else size
    new_w, new_h = int(round(width * target / long_side)), int(round(height * target / long_side))
    cx, cy = new_w // 2, new_h // 2
    if size == 224:
        half = min(cx, cy)
        box = (cx - half, cy - half, cx + half, cy + half)
    else:
        halfw = ((2 * cx) // patch_size) * patch_size // 2
        halfh = ((2 * cy) // patch_size) * patch_size // 2
        if not square_ok and new_w == new_h:
            halfh = 3 * halfw // 4
        box = (cx - halfw, cy - halfh, cx + halfw, cy + halfh)
    if box[2] - box[0] < patch_size or box[3] - box[1] < patch_size:
        raise ModelInputError(f"a {width}x{height} image is too thin for {patch_size}-pixel patches at size {size}")
    return (new_w, new_h), box


def preprocess_image(rgb: np.ndarray, *, size: int = 512, intrinsics: Intrinsics | None = None,
                     patch_size: int = 16, square_ok: bool = False) -> PreprocessedImage:
    """Resize and crop an RGB uint8 ``[H, W, 3]`` image for the network (see the module docstring).

    ``intrinsics``, if given, must describe the input image (``width``/``height`` equal to its size) and are
    returned adjusted to the output image.
    """
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ModelInputError(f"expected an RGB uint8 array [H, W, 3], got {getattr(rgb, 'dtype', type(rgb))} "
                              f"{getattr(rgb, 'shape', '')}")
    height, width = rgb.shape[:2]
    (new_w, new_h), (left, top, right, bottom) = target_geometry(width, height, size=size, patch_size=patch_size,
                                                                 square_ok=square_ok)
    if (new_w, new_h) != (width, height):
        interp = cv2.INTER_LANCZOS4 if max(width, height) > max(new_w, new_h) else cv2.INTER_CUBIC
        resized = cv2.resize(rgb, (new_w, new_h), interpolation=interp)
    else:
        resized = rgb
    out = np.ascontiguousarray(resized[top:bottom, left:right])
    k = None
    if intrinsics is not None:
        if (intrinsics.width, intrinsics.height) != (width, height):
            raise ModelInputError(f"intrinsics are for a {intrinsics.width}x{intrinsics.height} image but the image "
                                  f"is {width}x{height}")
        k = intrinsics.resized(width=new_w, height=new_h).cropped(left=left, top=top, width=right - left,
                                                                  height=bottom - top)
    return PreprocessedImage(img=normalize_rgb(out), rgb=out, true_shape=(out.shape[0], out.shape[1]),
                             resized_shape=(new_h, new_w), crop_offset=(left, top), intrinsics=k)
