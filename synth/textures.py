"""Procedural, tileable surface textures (numpy): power-law noise (coarse and fine), stripes, checkers, blobs,
plain, and clutter (overlapping shapes of many colours and sizes, a stand-in for photo-like surfaces).

Every texture is ``float32 [T, T, 3]`` RGB albedo in ``[0, 1]`` and tiles seamlessly (all patterns are periodic over
the tile), so the ray caster can wrap texture coordinates. Textures are slightly low-pass filtered so that they do
not alias when seen from a distance.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

TEXTURE_KINDS = ("noise", "fine", "stripes", "checker", "blobs", "plain", "clutter")
"""Pattern names a family may draw from."""


@dataclass(frozen=True)
class Palette:
    """How a family picks colours, in HSV (each value in ``[0, 1]``)."""

    hues: tuple[tuple[float, float], ...]
    """Hue intervals to draw from (uniform over their union)."""
    saturation: tuple[float, float]
    """Saturation range."""
    value: tuple[float, float]
    """Brightness range."""

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One RGB colour ``[3]`` float in ``[0, 1]``."""
        widths = np.array([b - a for a, b in self.hues])
        k = rng.choice(len(self.hues), p=widths / widths.sum())
        h = rng.uniform(*self.hues[k]) % 1.0
        s = rng.uniform(*self.saturation)
        v = rng.uniform(*self.value)
        return np.array(colorsys.hsv_to_rgb(h, s, v), dtype=np.float32)


def _freqs(size: int) -> tuple[np.ndarray, np.ndarray]:
    f = np.fft.fftfreq(size) * size
    return np.meshgrid(f, f, indexing="ij")


def _lowpass(img: np.ndarray, sigma_texels: float) -> np.ndarray:
    """Periodic Gaussian blur of ``[T, T, C]`` by FFT."""
    size = img.shape[0]
    fy, fx = _freqs(size)
    g = np.exp(-2 * (np.pi * sigma_texels / size) ** 2 * (fx ** 2 + fy ** 2))
    return np.real(np.fft.ifft2(np.fft.fft2(img, axes=(0, 1)) * g[:, :, None], axes=(0, 1))).astype(np.float32)


def power_noise(rng: np.random.Generator, size: int, *, beta: float) -> np.ndarray:
    """Periodic noise ``[T, T]`` with power spectrum ``~ 1 / f^beta``, normalised to ``[0, 1]``."""
    fy, fx = _freqs(size)
    f = np.sqrt(fx ** 2 + fy ** 2)
    f[0, 0] = 1.0
    spec = (rng.normal(size=(size, size)) + 1j * rng.normal(size=(size, size))) / f ** (beta / 2)
    spec[0, 0] = 0
    n = np.real(np.fft.ifft2(spec))
    return ((n - n.min()) / max(np.ptp(n), 1e-9)).astype(np.float32)


def _periodic_coords(size: int) -> tuple[np.ndarray, np.ndarray]:
    u = np.arange(size, dtype=np.float32) / size
    return np.meshgrid(u, u, indexing="xy")


def make_texture(rng: np.random.Generator, *, kind: str, palette: Palette, size: int = 64,
                 contrast: float = 1.0, grain: float = 0.03) -> np.ndarray:
    """One tileable texture ``float32 [size, size, 3]`` of the given ``kind`` (see :data:`TEXTURE_KINDS`).

    ``contrast`` in ``[0, 1]`` scales the difference between the pattern's colours; ``grain`` is the amplitude of
    fine per-texel noise.
    """
    if kind not in TEXTURE_KINDS:
        raise ValueError(f"unknown texture kind {kind!r}; use one of {TEXTURE_KINDS}")
    c0 = palette.sample(rng)
    c1 = palette.sample(rng)
    c1 = c0 + contrast * (c1 - c0)
    x, y = _periodic_coords(size)
    if kind == "noise":
        m = power_noise(rng, size, beta=rng.uniform(1.6, 3.0))
        m = np.clip((m - 0.5) * rng.uniform(1.2, 2.0) + 0.5, 0, 1)
    elif kind == "fine":  # a flatter spectrum: detail down to the texel
        m = power_noise(rng, size, beta=rng.uniform(0.3, 1.6))
        m = np.clip((m - 0.5) * rng.uniform(1.5, 2.5) + 0.5, 0, 1)
    elif kind == "stripes":
        kx, ky = (int(rng.integers(2, 9)), 0) if rng.random() < 0.5 else (0, int(rng.integers(2, 9)))
        if rng.random() < 0.3:
            kx, ky = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        phase = 2 * np.pi * (kx * x + ky * y) + rng.uniform(0, 2 * np.pi)
        m = 0.5 + 0.5 * np.tanh(rng.uniform(1.5, 6.0) * np.sin(phase))
    elif kind == "checker":
        n = int(rng.choice([2, 4, 6, 8]))
        m = ((np.floor(x * n) + np.floor(y * n)) % 2).astype(np.float32)
        m = 0.85 * m + 0.15 * power_noise(rng, size, beta=2.0)
    elif kind == "blobs":
        m = np.zeros((size, size), np.float32)
        for _ in range(int(rng.integers(4, 12))):
            cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.05, 0.18)
            dx = np.minimum(np.abs(x - cx), 1 - np.abs(x - cx))
            dy = np.minimum(np.abs(y - cy), 1 - np.abs(y - cy))
            m = np.maximum(m, np.exp(-(dx ** 2 + dy ** 2) / (2 * r * r)))
        m = np.clip(m * 1.3, 0, 1)
    elif kind == "clutter":
        return _clutter(rng, palette=palette, size=size, contrast=contrast, grain=grain)
    else:  # plain
        m = 0.5 + 0.5 * (power_noise(rng, size, beta=2.5) - 0.5) * 0.3
        c1 = c0 * 0.85
    tex = c0[None, None, :] * (1 - m[:, :, None]) + c1[None, None, :] * m[:, :, None]
    if kind == "blobs":  # extra colours for blobs
        c2 = palette.sample(rng)
        tex = tex * (1 - 0.4 * m[:, :, None]) + 0.4 * m[:, :, None] * c2
    tex = tex + grain * rng.normal(size=(size, size, 1)).astype(np.float32)
    tex = _lowpass(tex, 0.6)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def _clutter(rng: np.random.Generator, *, palette: Palette, size: int, contrast: float, grain: float) -> np.ndarray:
    """Overlapping rectangles and ellipses, each of its own palette colour, large ones first (periodic)."""
    x, y = _periodic_coords(size)
    base = palette.sample(rng)
    tex = np.broadcast_to(base, (size, size, 3)).copy()
    n = int(rng.integers(12, 40))
    for r in np.sort(rng.uniform(0.03, 0.3, size=n))[::-1]:
        cx, cy = rng.uniform(0, 1, size=2)
        dx = np.minimum(np.abs(x - cx), 1 - np.abs(x - cx))
        dy = np.minimum(np.abs(y - cy), 1 - np.abs(y - cy))
        aspect = rng.uniform(0.3, 1.0)
        box = rng.random() < 0.5
        inside = (dx < r) & (dy < r * aspect) if box else (dx / r) ** 2 + (dy / (r * aspect)) ** 2 < 1.0
        c = palette.sample(rng)
        tex[inside] = base + contrast * (c - base)
    tex = tex + grain * rng.normal(size=(size, size, 1)).astype(np.float32)
    tex = _lowpass(tex, 0.6)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)
