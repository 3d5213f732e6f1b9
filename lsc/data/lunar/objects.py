"""Rocks and craters: sampling (in size-independent units) and stamping into the fields.

Geometry is sampled in normalized units -- centres as fractions of (W, H), radii as
fractions of S = min(H, W) -- so one seed gives the same layout at every render size.

Crater (bowl with raised rim, Pike-like profile). With x = r / R(theta) the normalized
radius on a slightly elliptical, rotated footprint whose radius is perturbed by low
harmonics ``R(theta) = R (1 + sum_k a_k cos(k theta + phi_k))``::

    x <= 1:  h = -d + (d + t) x**alpha                 (bowl; alpha 2..4 steep fresh walls)
    x >  1:  h = t ((1 + (x-1)/w)**-3 - c) / (1 - c)    (ejecta blanket, thickness ~ r**-3)

where d = depth, t = rim height, c makes the blanket reach 0 at x = X_EXT. Degradation
delta in [0, 1] shallows the bowl (d *= 1 - 0.6 delta), erodes the rim (t *= 1 - 0.8
delta), softens the walls (alpha -> 1.6) and dims the bright halo of fresh craters, an
albedo gain ``1 + 0.35 (1 - delta)^1.5 / (1 + 2.5 (x - 1)^2)^2`` peaked on the rim.
The instance mask is the bowl, x < 1 (inside the rim crest).

Rock (irregular superquadric dome sitting on the terrain). With rho = r / R(theta) on a
rotated ellipse of axis ratio q and harmonic radius perturbation (k = 2..5)::

    rho < 1:  h = Hr (1 - rho**p)**(1/p) (1 + b n)

p = 2 is an ellipsoid cap, larger p a flat-topped block; n is a shared mid-frequency bump
field, b its strength. Heights of overlapping rocks combine by maximum; the instance mask is
the footprint rho < 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

X_EXT = 1.8  # ejecta blanket extent in crater radii


@dataclass(frozen=True)
class Crater:
    cx: float           # centre, fraction of W
    cy: float           # centre, fraction of H
    radius: float       # fraction of min(H, W)
    axis_ratio: float   # minor/major of the footprint ellipse
    angle: float        # ellipse orientation, radians
    depth: float        # fresh depth / radius
    rim: float          # fresh rim height / radius
    alpha: float        # fresh wall exponent
    degradation: float  # 0 fresh .. 1 heavily degraded
    harmonics: tuple[tuple[float, float], ...]  # (amplitude, phase) for k = 2, 3, 4


@dataclass(frozen=True)
class Rock:
    cx: float
    cy: float
    radius: float       # semi-major axis, fraction of min(H, W)
    axis_ratio: float
    angle: float
    height: float       # height / radius
    power: float        # superquadric exponent p
    bump: float         # surface bump strength b
    albedo: float       # albedo multiplier relative to the regolith
    specular: float     # specular coefficient ks
    harmonics: tuple[tuple[float, float], ...]  # (amplitude, phase) for k = 2..5


def power_law(rng: np.random.Generator, n: int, lo: float, hi: float, alpha: float
              ) -> np.ndarray:
    """n samples of a truncated Pareto law on [lo, hi]: N(>r) ~ r**-alpha (inverse CDF)."""
    u = rng.random(n)
    a, b = lo ** -alpha, hi ** -alpha
    return (a - u * (a - b)) ** (-1.0 / alpha)


def sample_craters(rng: np.random.Generator, n: int, r_range: tuple[float, float]
                   ) -> list[Crater]:
    radii = power_law(rng, n, r_range[0], r_range[1], alpha=1.8)
    u = rng.random((n, 9))
    out = []
    for i in range(n):
        ui = u[i]
        harm = tuple((float(0.02 + 0.05 * ui[6] / (k - 1)), float(2 * np.pi * ((ui[7] + k * ui[8]) % 1.0)))
                     for k in (2, 3, 4))
        out.append(Crater(
            cx=float(ui[0]), cy=float(ui[1]), radius=float(radii[i]),
            axis_ratio=float(0.82 + 0.18 * ui[2]), angle=float(np.pi * ui[3]),
            depth=float(0.22 + 0.2 * ui[4]), rim=float(0.05 + 0.07 * ui[5]),
            alpha=float(2.0 + 2.0 * ui[4]), degradation=float(ui[5] ** 0.7 * ui[6] ** 0.3),
            harmonics=harm))
    return out


def sample_rocks(rng: np.random.Generator, n: int, r_range: tuple[float, float]) -> list[Rock]:
    radii = power_law(rng, n, r_range[0], r_range[1], alpha=2.2)
    u = rng.random((n, 13))
    out = []
    for i in range(n):
        ui = u[i]
        harm = tuple((float((0.05 + 0.2 * ui[9]) / k ** 0.8),
                      float(2 * np.pi * ((ui[10] + k * ui[11]) % 1.0))) for k in (2, 3, 4, 5))
        out.append(Rock(
            cx=float(ui[0]), cy=float(ui[1]), radius=float(radii[i]),
            axis_ratio=float(0.5 + 0.5 * ui[2]), angle=float(np.pi * ui[3]),
            height=float(0.35 + 0.55 * ui[4]), power=float(1.6 + 2.6 * ui[5]),
            bump=float(0.05 + 0.15 * ui[6]), albedo=float(0.75 + 0.7 * ui[7]),
            specular=float(0.05 + 0.35 * ui[8] * ui[12]), harmonics=harm))
    return out


def _patch(cx: float, cy: float, extent: float, h: int, w: int):
    x0, x1 = max(0, int(np.floor(cx - extent))), min(w, int(np.ceil(cx + extent)) + 1)
    y0, y1 = max(0, int(np.floor(cy - extent))), min(h, int(np.ceil(cy + extent)) + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return y0, y1, x0, x1


_POLAR_CELLS = 48  # patches wider than this evaluate the angular terms on a coarser grid


def _polar(xs, ys, cx, cy, angle, q, harmonics):
    """Normalized radius on the rotated ellipse divided by the harmonic radius factor.

    For a patch longer than ``_POLAR_CELLS`` pixels the harmonic factor (smooth in angle)
    is computed on a grid ~``_POLAR_CELLS`` across placed where ``cv2.resize`` samples
    (bilinear), and resized up; the radius itself is always exact per pixel.
    """
    f32 = np.float32
    dx = xs[None, :] - f32(cx)
    dy = ys[:, None] - f32(cy)
    c, s = f32(np.cos(angle)), f32(np.sin(angle))
    u = dx * c + dy * s
    v = (dy * c - dx * s) * f32(1.0 / q)
    r = np.sqrt(u * u + v * v)
    nh, nw = r.shape
    n = max(nh, nw)
    if n > _POLAR_CELLS:
        k = n / _POLAR_CELLS
        lh, lw = max(2, round(nh / k)), max(2, round(nw / k))
        gx = xs[0] + (np.arange(lw, dtype=np.float32) + f32(0.5)) * f32(nw / lw) - f32(0.5)
        gy = ys[0] + (np.arange(lh, dtype=np.float32) + f32(0.5)) * f32(nh / lh) - f32(0.5)
        fac = _harmonic_factor(gx - f32(cx), gy - f32(cy), c, s, q, harmonics)
        fac = cv2.resize(fac, (nw, nh), interpolation=cv2.INTER_LINEAR)
    else:
        fac = _harmonic_factor(dx[0], dy[:, 0], c, s, q, harmonics)
    r /= fac
    return r


def _harmonic_factor(dx, dy, c, s, q, harmonics):
    """1 + sum_k a_k cos(k theta + phi_k) on the grid dx (W,) x dy (H,), float32 (H, W).

    With z = e^{i theta} and c_k = a_k e^{i phi_k} (k from 2), the sum is
    Re(z^2 (c_2 + z (c_3 + z (...)))) -- Horner in complex64.
    """
    f32 = np.float32
    u = dx[None, :] * c + dy[:, None] * s
    v = (dy[:, None] * c - dx[None, :] * s) * f32(1.0 / q)
    z = (u + 1j * v).astype(np.complex64)
    z /= np.maximum(np.abs(z), f32(1e-6))
    coef = [np.complex64(a * np.exp(1j * ph)) for a, ph in harmonics]
    acc = z * coef[-1]
    for ck in coef[-2::-1]:
        acc += ck
        acc *= z
    acc *= z
    out = acc.real.astype(np.float32)
    out += f32(1.0)
    return out


def stamp_crater(cr: Crater, height: np.ndarray, albedo: np.ndarray, axes) -> tuple | None:
    """Add crater ``cr`` to ``height`` and its halo to ``albedo`` in place.

    Returns ``(y0, y1, x0, x1, bowl_mask)`` of the touched patch, or None if off-image.
    """
    h, w = height.shape
    s = min(h, w)
    R = cr.radius * s
    cx, cy = cr.cx * w, cr.cy * h
    amp = sum(a for a, _ in cr.harmonics)
    p = _patch(cx, cy, X_EXT * R * (1 + amp) + 1, h, w)
    if p is None:
        return None
    y0, y1, x0, x1 = p
    xs, ys = axes
    x = _polar(xs[x0:x1], ys[y0:y1], cx, cy, cr.angle, cr.axis_ratio, cr.harmonics) / np.float32(R)
    dg = cr.degradation
    d = np.float32(cr.depth * (1 - 0.6 * dg) * R)
    t = np.float32(cr.rim * (1 - 0.8 * dg) * R)
    alpha = np.float32(cr.alpha * (1 - dg) + 1.6 * dg)
    wb = 0.35 + 0.4 * dg
    cut = (1 + (X_EXT - 1) / wb) ** -3
    inside = x < 1.0
    xi = np.minimum(x, np.float32(1.0))
    bowl = -d + (d + t) * xi ** alpha
    xo = x - np.float32(1.0)
    np.maximum(xo, np.float32(0.0), out=xo)
    xo *= np.float32(1.0 / wb)
    xo += np.float32(1.0)
    blanket = xo * xo
    blanket *= xo
    np.divide(np.float32(t / (1 - cut)), blanket, out=blanket)
    blanket -= np.float32(t * cut / (1 - cut))
    np.maximum(blanket, np.float32(0.0), out=blanket)
    height[y0:y1, x0:x1] += np.where(inside, bowl, blanket)
    # bright halo of fresh craters, peaked on the rim: b / (1 + 2.5 (x - 1)^2)^2
    d = x - np.float32(1.0)
    d *= d
    d *= np.float32(2.5)
    d += np.float32(1.0)
    d *= d
    np.divide(np.float32(0.35 * (1 - dg) ** 1.5), d, out=d)
    d += np.float32(1.0)
    albedo[y0:y1, x0:x1] *= d
    return y0, y1, x0, x1, inside


def stamp_rock(rk: Rock, rock_height: np.ndarray, albedo: np.ndarray, specular: np.ndarray,
               bump: np.ndarray, axes) -> tuple | None:
    """Raise ``rock_height`` (max-combine), set albedo/specular on the footprint, in place.

    Returns ``(y0, y1, x0, x1, footprint_mask)`` or None if off-image or sub-pixel.
    """
    h, w = rock_height.shape
    s = min(h, w)
    R = rk.radius * s
    cx, cy = rk.cx * w, rk.cy * h
    amp = sum(a for a, _ in rk.harmonics)
    p = _patch(cx, cy, R * (1 + amp) + 1, h, w)
    if p is None:
        return None
    y0, y1, x0, x1 = p
    xs, ys = axes
    rho = _polar(xs[x0:x1], ys[y0:y1], cx, cy, rk.angle, rk.axis_ratio, rk.harmonics) / np.float32(R)
    inside = rho < 1.0
    if not inside.any():
        return None
    pw = np.float32(rk.power)
    prof = np.power(np.maximum(1.0 - np.power(np.minimum(rho, np.float32(1.0)), pw), np.float32(0.0)),
                    np.float32(1.0) / pw)
    hr = np.float32(rk.height * R) * prof * (1.0 + np.float32(rk.bump) * bump[y0:y1, x0:x1])
    sl = (slice(y0, y1), slice(x0, x1))
    np.maximum(rock_height[sl], np.where(inside, hr, np.float32(0.0)), out=rock_height[sl])
    albedo[sl] = np.where(inside, albedo[sl] * np.float32(rk.albedo), albedo[sl])
    specular[sl] = np.where(inside, np.float32(rk.specular), specular[sl])
    return y0, y1, x0, x1, inside
