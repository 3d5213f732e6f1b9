"""Lighting, cast shadows, camera geometry and the sensor model.

Coordinates: x to the right, y down the image, z up out of the ground. The sun direction
(towards the sun) for elevation e and azimuth phi is ``L = (cos e cos phi, -cos e sin phi,
sin e)``: phi = 0 puts the sun to the right, 90 behind the far edge (back-lit), 270 behind
the camera (front-lit, near opposition).

Shading (radiance of a heightfield pixel with normal n = (-h_x, -h_y, 1) / |.|)::

    cos i = n.L,  cos e_v = n.V
    R  = 2 Lp cos i / (cos i + cos e_v) + (1 - Lp) cos i           (lunar-Lambert, McEwen)
    S  = ks (n.Hh)^16,  Hh = (L + V) / |L + V|                         (specular sheen/glints)
    B  = 1 + B0 / (1 + tan(g/2) / hw)                                  (opposition surge)
    radiance = A [ (R + S) B lit + amb ]                               (A: albedo)

with ``lit`` in [0, 1] from the cast-shadow sweep and g the phase angle between L and V.

Cast shadows (exact for a heightfield, all rays parallel): rotate the heightfield so the
sun lies towards -x; along a row, pixel j is shadowed iff some j' < j (sunward) has
``h[j'] > h[j] + (j - j') tan e``, i.e. iff ``max_{j'<j} G[j'] > G[j]`` with ``G = h + j
tan e``. That is one ``np.maximum.accumulate`` over the rotated grid; the deficit
``cummax(G) - G`` (in pixels of height) ramps through a ``softness`` band to give
anti-aliased hard edges, and the result is rotated back.

Sensor: linear signal ``x = gain * radiance``, shot + read noise ``x + sqrt(x k_shot +
sigma_read^2) N(0,1)``, clipped, square-root companded to 8 bits and mapped per channel
(white-balance tint) through a gamma-2.2 LUT to uint8 (see ``expose``).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from lsc.data.lunar.terrain import gaussian_bytes


def sun_vector(elev_deg: float, azim_deg: float) -> np.ndarray:
    e, p = np.radians(elev_deg), np.radians(azim_deg)
    return np.array([np.cos(e) * np.cos(p), -np.cos(e) * np.sin(p), np.sin(e)])


def view_vector(camera_elev_deg: float) -> np.ndarray:
    """Unit vector from the ground towards a camera looking up-image (-y) from that elevation."""
    c = np.radians(camera_elev_deg)
    return np.array([0.0, np.cos(c), np.sin(c)])


def cast_shadow(height: np.ndarray, elev_deg: float, azim_deg: float, scale: float = 1.0,
                softness: float = 0.6) -> np.ndarray:
    """Sunlit fraction in [0, 1] of every pixel of ``height`` (pixels), float32 (H, W).

    ``scale`` < 1 runs the sweep on a resized grid (heights rescaled accordingly) and
    resizes the result back: cost ~ scale**2, edges blur by ~1/scale pixels.
    """
    h, w = height.shape
    src = height
    if scale != 1.0:
        sw, sh = max(8, round(w * scale)), max(8, round(h * scale))
        src = cv2.resize(height, (sw, sh), interpolation=cv2.INTER_AREA) * np.float32(sw / w)
    sh, sw = src.shape
    a = 180.0 - azim_deg
    rad = np.radians(a)
    cw = int(np.ceil(abs(sh * np.sin(rad)) + abs(sw * np.cos(rad)))) + 2
    ch = int(np.ceil(abs(sh * np.cos(rad)) + abs(sw * np.sin(rad)))) + 2
    m = cv2.getRotationMatrix2D((sw / 2.0, sh / 2.0), a, 1.0)
    m[0, 2] += cw / 2.0 - sw / 2.0
    m[1, 2] += ch / 2.0 - sh / 2.0
    rot = cv2.warpAffine(src, m, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    rot += np.arange(cw, dtype=np.float32) * np.float32(np.tan(np.radians(elev_deg)))
    deficit = np.maximum.accumulate(rot, axis=1)
    deficit -= rot
    lit = 1.0 - deficit * np.float32(1.0 / softness)
    np.clip(lit, 0.0, 1.0, out=lit)
    back = cv2.warpAffine(lit, m, (sw, sh), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)
    if scale != 1.0:
        back = cv2.resize(back, (w, h), interpolation=cv2.INTER_LINEAR)
    return back


def opposition_surge(sun: np.ndarray, view: np.ndarray, b0: float = 0.8, hw: float = 0.06
                     ) -> float:
    """Shadow-hiding opposition surge factor B(g) for phase angle g between sun and view."""
    g = float(np.arccos(np.clip(np.dot(sun, view), -1.0, 1.0)))
    return 1.0 + b0 / (1.0 + np.tan(g / 2.0) / hw)


def lunar_lambert(cos_i, cos_e, lp: float):
    """McEwen lunar-Lambert reflectance factor (without albedo); 0 where cos i <= 0."""
    ci = np.maximum(cos_i, np.float32(0.0))
    ce = np.maximum(cos_e, np.float32(0.05))
    return ci * (np.float32(2 * lp) / (ci + ce) + np.float32(1 - lp))


def shade(height: np.ndarray, albedo: np.ndarray, specular: np.ndarray, lit: np.ndarray,
          sun: np.ndarray, view: np.ndarray, lp: float, ambient: float) -> np.ndarray:
    """Linear radiance of the ground-plane heightfield (see module docstring), float32 (H, W).

    ``ambient`` is absolute (radiance per unit albedo); the specular term is zero where
    cos i <= 0. The view vector has no x component (the camera looks along -y).
    """
    f = np.float32
    hx = cv2.Sobel(height, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    hy = cv2.Sobel(height, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    inv = cv2.magnitude(hx, hy)
    inv *= inv
    inv += f(1.0)
    cv2.sqrt(inv, dst=inv)
    cv2.divide(1.0, inv, dst=inv)

    def dot(v):
        d = cv2.addWeighted(hx, -float(v[0]), hy, -float(v[1]), float(v[2]))
        d *= inv
        return d

    ci = dot(sun)
    np.maximum(ci, f(0.0), out=ci)
    ce = hy * f(-view[1])
    ce += f(view[2])
    ce *= inv
    np.maximum(ce, f(0.05), out=ce)
    half = sun + view
    nh = dot(half / np.linalg.norm(half))
    np.maximum(nh, f(0.0), out=nh)
    for _ in range(4):
        nh *= nh  # (n.Hh)^16
    nh *= specular
    nh *= cv2.threshold(ci, 0.0, 1.0, cv2.THRESH_BINARY)[1]
    ce += ci
    cv2.divide(float(2 * lp), ce, dst=ce)
    ce += f(1 - lp)
    ce *= ci  # lunar-Lambert factor
    ce += nh
    ce *= lit
    ce *= f(opposition_surge(sun, view))
    ce += f(ambient)
    ce *= albedo
    return ce


AE_PERCENTILE = 95.0
AE_TARGET = 0.78


def auto_exposure_gain(radiance: np.ndarray, sky_rows: int = 0) -> float:
    """Gain that puts the 95th percentile of the ground radiance at display value 0.78.

    The camera's nominal auto-exposure; the scene's exposure factor multiplies it. The
    percentile is taken on a stride-8 subsample (1/64 of the pixels) below the sky band.
    """
    sub = radiance[sky_rows::8, ::8]
    ref = float(np.percentile(sub, AE_PERCENTILE)) if sub.size else 0.0
    return linear_for_display(AE_TARGET) / max(ref, 1e-6)


def perspective_matrix(size: tuple[int, int], horizon: float, near_width: float) -> np.ndarray:
    """Homography image -> ground plane for a forward-tilted camera.

    Image rows ``[horizon*H, H]`` see the ground rectangle; its far edge spans the full
    image width at row ``horizon*H`` and its near edge ``near_width`` of the ground width
    at the bottom row (so near objects are magnified, far ones foreshortened).
    """
    h, w = size
    top = horizon * h
    img = np.float32([[0, top], [w, top], [w, h], [0, h]])
    s = near_width
    ground = np.float32([[0, 0], [w, 0], [w * (1 + s) / 2, h], [w * (1 - s) / 2, h]])
    return cv2.getPerspectiveTransform(img, ground)


def warp_to_image(ground: np.ndarray, hmat: np.ndarray, horizon_row: int, nearest: bool
                  ) -> np.ndarray:
    """Resample a ground-plane array into the camera image; rows above the horizon are 0."""
    h, w = ground.shape[:2]
    flags = (cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP
    out = cv2.warpPerspective(ground, hmat, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)
    if horizon_row > 0:
        out[:horizon_row] = 0
    return out


def ground_to_image_points(hmat: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map ground-plane points (N, 2) to image coordinates with the inverse homography."""
    inv = np.linalg.inv(hmat)
    p = np.c_[pts, np.ones(len(pts))] @ inv.T
    return p[:, :2] / p[:, 2:3]


@lru_cache(maxsize=8)
def _radial2(h: int, w: int) -> np.ndarray:
    ys = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / (h / 2)
    xs = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / (w / 2)
    r2 = (ys[:, None] ** 2 + xs[None, :] ** 2) * np.float32(0.5)
    r2.setflags(write=False)
    return r2


def vignette(img: np.ndarray, strength: float) -> np.ndarray:
    """Multiply by ``1 - strength * (r / r_corner)**2`` in place (r from the image centre)."""
    if strength > 0:
        h, w = img.shape
        img *= 1.0 - np.float32(strength) * _radial2(h, w)
    return img


@lru_cache(maxsize=16)
def display_luts(tint: tuple[float, float, float]) -> tuple[np.ndarray, ...]:
    """Per-channel LUTs: square-root-companded 8-bit code -> gamma-2.2 display uint8.

    Code c stands for linear signal (c / 255)**2; channel k shows ``tint[k]`` times it.
    """
    x = (np.arange(256, dtype=np.float64) / 255.0) ** 2
    out = []
    for t in tint:
        lut = np.round(255.0 * np.clip(x * t, 0.0, 1.0) ** (1 / 2.2)).astype(np.uint8)
        lut.setflags(write=False)
        out.append(lut)
    return tuple(out)


def expose(radiance: np.ndarray, gain: float, tint: tuple[float, float, float],
           read_sigma: float, shot_k: float, rng: np.random.Generator) -> np.ndarray:
    """Sensor model: linear radiance (H, W) -> uint8 RGB (H, W, 3).

    ``x = gain * radiance``; ``x + sqrt(x k_shot + sigma_read^2) N(0, 1)`` clipped to [0, 1]
    is square-root companded to an 8-bit code (as flight cameras compress 12-bit samples),
    then each channel maps the code through its white-balance tint and gamma 2.2. Noise is
    one luminance field shared by the channels (demosaicing correlates channel noise; the
    regolith is nearly achromatic).
    """
    sig = radiance * np.float32(gain)
    sigma = sig * np.float32(shot_k)
    sigma += np.float32(read_sigma ** 2)
    cv2.sqrt(sigma, dst=sigma)
    noise = gaussian_bytes(rng, sig.shape)
    noise *= sigma
    noise += sig
    np.clip(noise, 0.0, 1.0, out=noise)
    cv2.sqrt(noise, dst=noise)
    code = cv2.convertScaleAbs(noise, alpha=255.0)
    return cv2.merge([cv2.LUT(code, lut) for lut in display_luts(tuple(tint))])


def linear_for_display(value: float) -> float:
    """Linear signal whose display value (gamma 2.2) is ``value`` in [0, 1]."""
    return float(value) ** 2.2
