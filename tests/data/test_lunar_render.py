"""Lighting, shadow sweep, sensor and object primitives of the lunar generator."""

from __future__ import annotations

import numpy as np
import pytest

from lsc.data.lunar import objects, render, terrain


@pytest.mark.parametrize("azim, direction", [(0.0, (0, -1)), (180.0, (0, 1)), (90.0, (1, 0)),
                                             (270.0, (-1, 0))])
def test_shadow_of_a_pillar_points_away_from_the_sun(azim, direction):
    """A 10-px pillar under a 20-degree sun casts a shadow ~10 / tan(20) = 27.5 px long."""
    h = np.zeros((128, 128), np.float32)
    h[62:66, 62:66] = 10.0
    lit = render.cast_shadow(h, 20.0, azim)
    dy, dx = direction
    length = 0
    y, x = 63 + dy * 3, 63 + dx * 3
    while 0 <= y < 128 and 0 <= x < 128 and lit[y, x] < 0.5:
        length += 1
        y, x = y + dy, x + dx
    assert abs(length - 10.0 / np.tan(np.radians(20.0))) <= 3
    # the opposite (sunward) side is lit
    assert lit[63 - dy * 10, 63 - dx * 10] > 0.99
    assert lit[5:20, 5:20].min() > 0.99  # far from the pillar: flat ground is lit


def test_shadow_scale_close_to_full_resolution():
    """The half-resolution sweep (the default at 640 px) keeps object shadows."""
    rng = np.random.default_rng(0)
    h = terrain.base_heightfield(rng, (320, 320), 1.0)
    h[100:110, 100:110] += 12.0
    h[200:204, 150:156] += 6.0
    full = render.cast_shadow(h, 6.0, 33.0) > 0.5
    half = render.cast_shadow(h, 6.0, 33.0, scale=0.5) > 0.5
    assert (full != half).mean() < 0.03
    assert 0.01 < (~half).mean() and (~half).sum() > 0.7 * (~full).sum()


def test_flat_ground_shading_is_lunar_lambert():
    h = np.zeros((32, 32), np.float32)
    alb = np.full((32, 32), 0.12, np.float32)
    spec = np.zeros_like(h)
    lit = np.ones_like(h)
    sun, view = render.sun_vector(30.0, 45.0), render.view_vector(90.0)
    rad = render.shade(h, alb, spec, lit, sun, view, 0.7, 0.01)
    ci, ce = np.sin(np.radians(30.0)), 1.0
    expected = 0.12 * ((ci * (1.4 / (ci + ce) + 0.3)) * render.opposition_surge(sun, view) + 0.01)
    np.testing.assert_allclose(rad, expected, rtol=1e-5)
    shadowed = render.shade(h, alb, spec, np.zeros_like(h), sun, view, 0.7, 0.01)
    np.testing.assert_allclose(shadowed, 0.12 * 0.01, rtol=1e-5)


def test_opposition_surge_peaks_at_zero_phase():
    v = render.view_vector(30.0)
    assert render.opposition_surge(v, v) == pytest.approx(1.8)
    assert render.opposition_surge(render.sun_vector(30.0, 90.0), v) < 1.1


def test_expose_noise_free_maps_through_gamma():
    rad = np.linspace(0.0, 1.2, 64 * 64, dtype=np.float32).reshape(64, 64)
    img = render.expose(rad, 1.0, (1.0, 1.0, 1.0), 0.0, 0.0, np.random.default_rng(0))
    assert img.dtype == np.uint8 and img.shape == (64, 64, 3)
    expected = np.clip(rad, 0, 1) ** (1 / 2.2) * 255
    assert np.abs(img[..., 0].astype(float) - expected).max() <= 3
    assert (img[..., 0] == img[..., 1]).all()
    assert img[-1, -1, 0] == 255 and img[0, 0, 0] == 0


def test_normal_table_and_gaussian_bytes():
    t = terrain.normal_table()
    assert t.shape == (256,) and abs(float(t.mean())) < 1e-6 and abs(float(t.std()) - 1) < 1e-6
    n = terrain.gaussian_bytes(np.random.default_rng(1), (300, 300))
    assert abs(float(n.mean())) < 0.02 and abs(float(n.std()) - 1) < 0.02


def test_perspective_matrix_maps_frame_to_ground():
    hm = render.perspective_matrix((100, 200), 0.2, 0.5)
    ground = np.array([[0, 0], [200, 0], [150, 100], [50, 100]], float)
    img = render.ground_to_image_points(hm, ground)
    np.testing.assert_allclose(img, [[0, 20], [200, 20], [200, 100], [0, 100]], atol=1e-6)


def test_harmonic_factor_matches_cosine_series():
    dx = np.linspace(-20, 20, 41, dtype=np.float32)
    dy = np.linspace(-15, 15, 31, dtype=np.float32)
    ang, q = 0.7, 0.6
    c, s = np.float32(np.cos(ang)), np.float32(np.sin(ang))
    harm = ((0.1, 0.3), (0.05, 1.2), (0.02, 2.0), (0.01, -0.5))
    got = objects._harmonic_factor(dx, dy, c, s, q, harm)
    u = dx[None] * c + dy[:, None] * s
    v = (dy[:, None] * c - dx[None] * s) / q
    th = np.arctan2(v, u)
    ref = 1 + sum(a * np.cos(k * th + ph) for k, (a, ph) in enumerate(harm, start=2))
    keep = np.hypot(u, v) > 1e-3
    np.testing.assert_allclose(got[keep], ref[keep], atol=1e-5)


def test_power_law_bounds_and_skew():
    r = objects.power_law(np.random.default_rng(0), 5000, 0.01, 0.1, 2.0)
    assert r.min() >= 0.01 and r.max() <= 0.1
    assert np.median(r) < 0.02  # N(>r) ~ r^-2: most objects are small


def test_crater_profile_depth_and_rim():
    h = np.zeros((200, 200), np.float32)
    alb = np.ones_like(h)
    cr = objects.Crater(cx=0.5, cy=0.5, radius=0.2, axis_ratio=1.0, angle=0.0, depth=0.3, rim=0.1,
                        alpha=3.0, degradation=0.0, harmonics=((0.0, 0.0),) * 3)
    y0, y1, x0, x1, bowl = objects.stamp_crater(cr, h, alb, terrain.pixel_axes(200, 200))
    R = 40.0
    assert h[100, 100] == pytest.approx(-0.3 * R, rel=1e-3)
    assert h[100, 140] == pytest.approx(0.1 * R, rel=0.05)  # rim crest at x = 1
    assert h[100, 100 + 80] < 0.1 * R * 0.1  # blanket decays
    assert bowl.sum() == pytest.approx(np.pi * R * R, rel=0.05)
    assert alb[100, 140] > 1.3 and alb[100, 100] < 1.05  # bright halo on the rim


def test_rock_height_and_footprint():
    rh = np.zeros((100, 100), np.float32)
    alb = np.ones_like(rh)
    spec = np.zeros_like(rh)
    rk = objects.Rock(cx=0.5, cy=0.5, radius=0.2, axis_ratio=0.5, angle=0.0, height=0.8, power=2.0,
                      bump=0.0, albedo=1.3, specular=0.4, harmonics=((0.0, 0.0),) * 4)
    *_, foot = objects.stamp_rock(rk, rh, alb, spec, np.zeros_like(rh), terrain.pixel_axes(100, 100))
    assert rh.max() == pytest.approx(0.8 * 20, rel=1e-3)
    assert foot.sum() == pytest.approx(np.pi * 20 * 10, rel=0.08)  # ellipse 20 x 10 px
    assert alb.max() == pytest.approx(1.3) and spec.max() == pytest.approx(0.4)
