"""Procedural, tileable textures and their mip-mapped sampling.

Every texture is a periodic (S, S, 3) float32 image in [0, 1] made from band-limited noise
(white noise filtered in the Fourier domain, so it tiles exactly) and simple patterns
(planks, tiles, weave, stripes, paintings). Surfaces sample them at 2-D coordinates taken
from *world-fixed* object coordinates, so a surface point has the same colour from every
view; :func:`sample_texture` picks a mip level from the pixel footprint (trilinear), which
keeps distant surfaces from aliasing into view-dependent speckle.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft

TEXTURE_SIZE = 512
_REMAP_COLS = 1024


def fourier_noise(
    rng: np.random.Generator, size: int, scale: float, beta: float = 2.0, aniso: float = 1.0
) -> np.ndarray:
    """Tileable noise (size, size) float32, zero mean and unit std.

    ``scale``: feature size in texels of a 512-texel texture (frequencies above ~1/scale are
    damped; textures of other sizes look the same, only sharper or blurrier);
    ``beta``: spectral slope (2 = smooth clouds, 1 = rough); ``aniso`` > 1 stretches features
    along the first (row) axis.
    """
    white = rng.standard_normal((size, size), dtype=np.float32)
    fy = np.fft.fftfreq(size).astype(np.float32)[:, None] * aniso
    fx = np.fft.rfftfreq(size).astype(np.float32)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2) * np.exp(-((f * scale * size / TEXTURE_SIZE) ** 2))
    amp[0, 0] = 0.0
    n = scipy.fft.irfft2(scipy.fft.rfft2(white) * amp, s=(size, size))
    n -= n.mean()
    return (n / (n.std() + 1e-12)).astype(np.float32)


def _grey(x: np.ndarray) -> np.ndarray:
    return np.repeat(np.clip(x, 0, 1)[..., None], 3, axis=2).astype(np.float32)


def _plaster(rng, s):
    n = 0.6 * fourier_noise(rng, s, 40) + 0.4 * fourier_noise(rng, s, 6, beta=1.0)
    return _grey(0.86 + 0.07 * n)


def _wallpaper(rng, s):
    u = np.arange(s, dtype=np.float32)[None, :] / s
    v = np.arange(s, dtype=np.float32)[:, None] / s
    k = int(rng.integers(6, 12))
    stripes = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * k * u))
    motif = np.sin(2 * np.pi * 2 * k * u) * np.sin(2 * np.pi * k * v)
    n = fourier_noise(rng, s, 20)
    g = 0.80 + 0.08 * stripes + 0.04 * motif + 0.04 * n
    return _grey(np.broadcast_to(g, (s, s)))


def _wood(rng, s):
    grain = fourier_noise(rng, s, 8, aniso=12.0)
    rings = np.sin(2 * np.pi * (np.arange(s)[None, :] / s * int(rng.integers(5, 10)) + 0.6 * grain))
    g = 0.72 + 0.12 * rings + 0.08 * fourier_noise(rng, s, 30, aniso=4.0)
    base = np.array([1.0, 0.82, 0.62], np.float32)
    return np.clip(_grey(g) * base, 0, 1)


def _planks(rng, s):
    img = _wood(rng, s)
    rows = int(rng.integers(4, 7))  # planks per tile along v
    v = np.arange(s)
    plank = v * rows // s
    tint = 0.85 + 0.3 * rng.random(rows)
    img *= tint[plank][:, None, None]
    offsets = rng.integers(0, s, rows)
    for r in range(rows):  # butt joints at random positions along each plank
        img[plank == r, offsets[r] : offsets[r] + max(1, s // 256)] *= 0.55
    seam = (v * rows) % s < max(2, s // 256)
    img[seam] *= 0.5
    return np.clip(img, 0, 1)


def _tiles(rng, s):
    n_t = int(rng.integers(3, 6))
    u, v = np.meshgrid(np.arange(s), np.arange(s))
    cell = (u * n_t // s) + n_t * (v * n_t // s)
    tint = 0.80 + 0.2 * rng.random(n_t * n_t)
    g = tint[cell] + 0.05 * fourier_noise(rng, s, 10)
    line = max(1, s // 128)
    grout = ((u * n_t) % s < line) | ((v * n_t) % s < line)
    g[grout] = 0.45
    return _grey(g)


def _fabric(rng, s):
    u, v = np.meshgrid(np.arange(s), np.arange(s))
    period = max(2, int(rng.integers(4, 9)) * s // TEXTURE_SIZE)
    weave = np.sin(2 * np.pi * u / period) * np.sin(2 * np.pi * v / period)
    g = 0.75 + 0.06 * weave + 0.12 * fourier_noise(rng, s, 25)
    return _grey(g)


def _metal(rng, s):
    g = (
        0.70
        + 0.10 * fourier_noise(rng, s, 3, beta=1.0, aniso=30.0)
        + 0.05 * fourier_noise(rng, s, 60)
    )
    return _grey(g)


def _cardboard(rng, s):
    img = _grey(0.80 + 0.08 * fourier_noise(rng, s, 12, beta=1.5))
    for _ in range(int(rng.integers(2, 6))):  # printed labels / tape
        x0, y0 = (rng.random(2) * 0.875 * s).astype(int)
        w, h = (rng.uniform(0.03, 0.4, 2) * s).astype(int) + 1
        img[y0 : y0 + h, x0 : x0 + w] = rng.random(3) * 0.8 + 0.1
    return np.clip(img, 0, 1)


def _painting(rng, s):
    """Colourful abstract picture: coloured low-frequency noise plus random shapes."""
    img = np.stack([fourier_noise(rng, s, 60) for _ in range(3)], -1)
    img = 0.5 + 0.18 * img
    u, v = np.meshgrid(np.arange(s), np.arange(s))
    for _ in range(int(rng.integers(6, 16))):
        cx, cy = rng.integers(0, s, 2)
        r = int(rng.uniform(0.05, 0.25) * s) + 1
        color = rng.random(3)
        if rng.random() < 0.5:
            mask = (u - cx) ** 2 + (v - cy) ** 2 < r * r
        else:
            mask = (abs(u - cx) < r) & (abs(v - cy) < r * rng.uniform(0.3, 1.0))
        img[mask] = 0.7 * color + 0.3 * img[mask]
    img += 0.04 * fourier_noise(rng, s, 4, beta=1.0)[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def _books(rng, s):
    """Book spines: vertical bands of random colours (the tint is white for books)."""
    img = np.empty((s, s, 3), np.float32)
    x = 0
    while x < s:
        w = max(2, int(rng.uniform(0.025, 0.08) * s))
        img[:, x : x + w] = rng.random(3) * 0.8 + 0.1
        img[s // 5 : s // 5 + max(1, s // 80), x : x + w] *= 0.6  # title band
        x += w
    img *= (0.9 + 0.1 * fourier_noise(rng, s, 8))[..., None]
    return np.clip(img, 0, 1)


TEXTURE_KINDS = {
    "plaster": _plaster,
    "wallpaper": _wallpaper,
    "wood": _wood,
    "planks": _planks,
    "tiles": _tiles,
    "fabric": _fabric,
    "metal": _metal,
    "cardboard": _cardboard,
    "painting": _painting,
    "books": _books,
}
"""Texture generators by kind: ``fn(rng, size) -> (size, size, 3) float32``."""


@dataclass
class MipTexture:
    """A tileable texture and its mip pyramid (level 0 = full resolution)."""

    name: str
    levels: list[np.ndarray]

    @classmethod
    def from_image(cls, name: str, image: np.ndarray) -> "MipTexture":
        levels = [np.ascontiguousarray(image, dtype=np.float32)]
        while levels[-1].shape[0] > 4:
            h = levels[-1].shape[0] // 2
            levels.append(cv2.resize(levels[-1], (h, h), interpolation=cv2.INTER_AREA))
        return cls(name, levels)

    @property
    def size(self) -> int:
        return self.levels[0].shape[0]


def make_texture(kind: str, rng: np.random.Generator, size: int = TEXTURE_SIZE) -> MipTexture:
    """Generate a texture of ``kind`` (a key of ``TEXTURE_KINDS``)."""
    return MipTexture.from_image(kind, TEXTURE_KINDS[kind](rng, size))


def sample_texture(tex: MipTexture, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear sample of ``tex`` at tile coordinates ``u``, ``v`` (N,) (1.0 = one tile;
    the texture repeats) and level of detail ``lod`` (N,) (0 = full resolution; level ``k``
    has texels ``2**k`` larger). Returns (N, 3) float32."""
    n = len(u)
    out = np.empty((n, 3), np.float32)
    if n == 0:
        return out
    top = len(tex.levels) - 1
    lod = np.clip(lod, 0.0, top).astype(np.float32, copy=False)
    lo = lod.astype(np.int8)
    fu = np.mod(u, 1.0, dtype=np.float32)
    fv = np.mod(v, 1.0, dtype=np.float32)
    for level in np.nonzero(np.bincount(lo, minlength=top + 1))[0]:
        if level == lo[0] and np.all(lo == level):
            sel = slice(None)
        else:
            sel = np.nonzero(lo == level)[0]
        a = _bilinear(tex.levels[level], fu[sel], fv[sel])
        if level < top:
            w_hi = (lod[sel] - np.float32(level))[:, None]
            a += w_hi * (_bilinear(tex.levels[level + 1], fu[sel], fv[sel]) - a)
        out[sel] = a
    return out


def _bilinear(img: np.ndarray, fu: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """Wrap-around bilinear lookup of ``img`` (S, S, 3) at ``fu``, ``fv`` (M,) in [0, 1)."""
    m = len(fu)
    s = img.shape[0]
    rows = -(-m // _REMAP_COLS)  # cv2.remap wants maps under 32767 rows: lay them out as a block
    maps = np.zeros((2, rows * _REMAP_COLS), np.float32)
    maps[0, :m] = fu * s - 0.5
    maps[1, :m] = fv * s - 0.5
    maps = maps.reshape(2, rows, _REMAP_COLS)
    val = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return val.reshape(-1, 3)[:m]
