"""Regolith heightfield and albedo: multi-octave value noise.

Value noise here is a Laplacian-pyramid reconstruction: start from a ``g0 x g0`` grid of
independent N(0, 1) values, repeatedly upsample it (bicubic) to the next grid size
``2 g`` and add a fresh grid scaled by ``persistence**k``, then resize the result once to
the output size. The power spectrum falls off like ``f**(-2 - 2 log2(1/persistence))``
(``persistence = 0.5`` gives the f^-4 spectrum of fractional Brownian terrain, H = 1),
and the cost is one full-size resize plus ~4/3 of the largest grid, not one full-size
resize per octave.

Grids whose size does not depend on the output size (the *structural* octaves) are drawn
first, so the same seed gives the same large-scale terrain at every render size; the
*grain* octave (a grid that follows the pixel count) is drawn last from its own stream.

All arrays are float32; heights are in pixels of the render (they scale with the image),
so slopes -- and therefore shading and shadow lengths -- are resolution independent.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

_NORMAL_LEVELS = 256


@lru_cache(maxsize=1)
def normal_table() -> np.ndarray:
    """256 N(0, 1) quantiles at (k + 0.5) / 256, rescaled to unit variance (read-only).

    Looking uniform random bytes up in it (``cv2.LUT``) gives Gaussian noise ~20x faster
    than ``Generator.standard_normal`` (the 256-level quantization is far below what a
    sensor noise model can resolve; tails are truncated at 2.9 sigma).
    """
    from statistics import NormalDist

    nd = NormalDist()
    q = np.array([nd.inv_cdf((k + 0.5) / _NORMAL_LEVELS) for k in range(_NORMAL_LEVELS)],
                 dtype=np.float64)
    q /= q.std()
    out = q.astype(np.float32)
    out.setflags(write=False)
    return out


def gaussian_bytes(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Unit-variance Gaussian float32 noise (H, W) from random bytes (see normal_table)."""
    h, w = shape
    idx = np.frombuffer(rng.bytes(h * w), dtype=np.uint8).reshape(h, w)
    return cv2.LUT(idx, normal_table())


def _grid_shape(g: int, h: int, w: int) -> tuple[int, int]:
    s = min(h, w)
    return max(2, round(g * h / s)), max(2, round(g * w / s))


def pyramid_noise(rng: np.random.Generator, size: tuple[int, int], base: int, levels: int,
                  persistence: float) -> np.ndarray:
    """Zero-mean fractal value noise of ``size`` with ``levels`` octaves from grid ``base``.

    Octave k has grid ``base * 2**k`` (along the shorter side) and amplitude
    ``persistence**k``. Returns float32 (H, W).
    """
    h, w = size
    gy, gx = _grid_shape(base, h, w)
    acc = rng.standard_normal((gy, gx), dtype=np.float32)
    amp = 1.0
    for k in range(1, levels):
        amp *= persistence
        gy, gx = _grid_shape(base * 2 ** k, h, w)
        acc = cv2.resize(acc, (gx, gy), interpolation=cv2.INTER_CUBIC)
        acc += amp * rng.standard_normal((gy, gx), dtype=np.float32)
    return cv2.resize(acc, (w, h), interpolation=cv2.INTER_CUBIC)


def grain_noise(rng: np.random.Generator, size: tuple[int, int], cells: float) -> np.ndarray:
    """Fine regolith grain: Gaussian value noise with one value per ``cells`` pixels, (H, W)."""
    h, w = size
    gy, gx = max(2, round(h / cells)), max(2, round(w / cells))
    g = gaussian_bytes(rng, (gy, gx))
    if (gy, gx) == (h, w):
        return g.copy()
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_LINEAR)


def base_heightfield(rng: np.random.Generator, size: tuple[int, int], roughness: float
                     ) -> np.ndarray:
    """Structural regolith relief in pixels: gentle undulations plus small-scale roughness.

    RMS height is ``0.006 * roughness * min(H, W)`` for the 4..128-cell octaves; the local
    RMS slope is then ~0.05-0.15, so a sun below ~5 degrees puts part of the bare ground in
    shadow (the terminator look) while a 40-degree sun shadows only objects.
    """
    s = min(size)
    n = pyramid_noise(rng, size, base=4, levels=6, persistence=0.45)
    return n * np.float32(0.006 * roughness * s)


def albedo_field(rng: np.random.Generator, size: tuple[int, int], base_albedo: float,
                 contrast: float) -> np.ndarray:
    """Normal albedo: patchy mare/highland-like variation around ``base_albedo``, (H, W)."""
    n = pyramid_noise(rng, size, base=3, levels=4, persistence=0.6)
    np.clip(n, -1.5, 1.5, out=n)
    n *= np.float32(base_albedo * contrast / 1.5)
    n += np.float32(base_albedo)
    return n


@lru_cache(maxsize=8)
def pixel_axes(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Cached read-only column (W,) and row (H,) pixel-centre coordinates, float32."""
    xs = np.arange(w, dtype=np.float32)
    ys = np.arange(h, dtype=np.float32)
    xs.setflags(write=False)
    ys.setflags(write=False)
    return xs, ys
