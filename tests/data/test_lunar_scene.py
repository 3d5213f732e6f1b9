"""Synthetic lunar scene generator: determinism, label consistency, lighting behaviour."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lsc.data.lunar import CRATER, ROCK, SceneParams, generate_scene, render_image
from lsc.errors import LscInputError

SIZE = (160, 160)


def _boxes_from_masks(masks):
    out = []
    for m in masks:
        ys, xs = np.nonzero(m)
        out.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    return np.asarray(out, dtype=np.float32).reshape(-1, 4)


def test_same_seed_same_bytes_and_seeds_differ():
    a, b = generate_scene(11, SIZE), generate_scene(11, SIZE)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.masks.tobytes() == b.masks.tobytes()
    assert np.array_equal(a.classes, b.classes) and np.array_equal(a.boxes, b.boxes)
    assert a.meta == b.meta
    c = generate_scene(12, SIZE)
    assert a.image.tobytes() != c.image.tobytes()


def test_render_image_matches_generate_scene():
    for seed in (0, 5):
        assert np.array_equal(render_image(seed, SIZE), generate_scene(seed, SIZE).image)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_labels_consistent(seed):
    p = SceneParams()
    s = generate_scene(seed, SIZE, p)
    k = len(s.classes)
    assert s.image.shape == SIZE + (3,) and s.image.dtype == np.uint8
    assert s.masks.shape == (k,) + SIZE and s.masks.dtype == bool
    assert s.boxes.shape == (k, 4) and s.classes.shape == (k,)
    assert set(s.classes.tolist()) <= {ROCK, CRATER}
    assert (s.masks.sum(axis=(1, 2)) >= p.min_pixels).all()
    assert np.array_equal(s.boxes, _boxes_from_masks(s.masks))
    # occlusion-aware: every pixel belongs to at most one visible instance
    assert (s.masks.sum(axis=0) <= 1).all()
    assert s.meta["n_instances"] == k
    assert 3.0 <= s.meta["sun_elevation_deg"] <= 40.0
    assert 0.0 <= s.meta["sun_azimuth_deg"] < 360.0


def test_both_classes_occur():
    classes = np.concatenate([generate_scene(s, SIZE).classes for s in range(6)])
    assert (classes == ROCK).sum() > 10 and (classes == CRATER).sum() > 2


def test_illumination_does_not_move_objects():
    """Fixing the sun elevation changes the lighting only, not the layout or the labels."""
    lo = generate_scene(4, SIZE, SceneParams(sun_elevation_deg=5.0))
    hi = generate_scene(4, SIZE, SceneParams(sun_elevation_deg=40.0))
    assert np.array_equal(lo.masks, hi.masks)
    assert lo.image.tobytes() != hi.image.tobytes()


def _dark_fraction(img):
    luma = img.astype(np.float32).mean(axis=2)
    return float((luma < 0.35 * np.median(luma)).mean())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_low_sun_casts_more_shadow(seed):
    common = dict(exposure=1.0, noise_sigma=0.001, shot_noise=1e-4, perspective=0.0, vignetting=0.0)
    low = generate_scene(seed, SIZE, SceneParams(sun_elevation_deg=5.0, **common))
    high = generate_scene(seed, SIZE, SceneParams(sun_elevation_deg=40.0, **common))
    assert _dark_fraction(low.image) > _dark_fraction(high.image) + 0.03


def test_exposure_scales_brightness():
    dark = generate_scene(2, SIZE, SceneParams(exposure=0.2)).image.mean()
    nominal = generate_scene(2, SIZE, SceneParams(exposure=1.0)).image.mean()
    bright = generate_scene(2, SIZE, SceneParams(exposure=2.5)).image.mean()
    assert dark < nominal < bright


def test_noise_sigma_adds_noise():
    def hf(img):
        g = img.astype(np.float32).mean(axis=2)
        return float(np.abs(np.diff(g, axis=1)).mean())
    quiet = generate_scene(6, SIZE, SceneParams(noise_sigma=0.001, shot_noise=1e-4))
    loud = generate_scene(6, SIZE, SceneParams(noise_sigma=0.05, shot_noise=1e-4))
    assert hf(loud.image) > 1.5 * hf(quiet.image)


def test_sky_band_is_black():
    s = generate_scene(1, SIZE, SceneParams(perspective=1.0, sky=1.0, noise_sigma=0.0, shot_noise=0.0))
    rows = s.meta["horizon_row"]
    assert rows > 0
    assert (s.image[:rows] == 0).all()
    assert not s.masks[:, :rows].any()


def test_black_and_flat_frames():
    b = generate_scene(3, SIZE, SceneParams(kind="black"))
    assert not b.image.any() and len(b.classes) == 0 and b.masks.shape == (0,) + SIZE
    f = generate_scene(3, SIZE, SceneParams(kind="flat"))
    assert abs(float(f.image.mean()) - 127.5) < 3 and float(f.image.std()) < 2.0
    assert len(f.classes) == 0


def test_any_size_and_resolution_independent_layout():
    s = generate_scene(8, (96, 200))
    assert s.image.shape == (96, 200, 3) and s.masks.shape[1:] == (96, 200)
    p = SceneParams(min_pixels=1, perspective=0.0)
    big, small = generate_scene(9, (320, 320), p), generate_scene(9, (160, 160), p)
    assert (big.meta["n_rocks"], big.meta["n_craters"]) == (small.meta["n_rocks"], small.meta["n_craters"])
    # the same objects at both sizes: the union of the big masks, halved, covers the small one
    ub = cv2.resize(big.masks.any(0).astype(np.float32), (160, 160), interpolation=cv2.INTER_AREA) > 0.5
    us = small.masks.any(0)
    assert (ub & us).sum() / (ub | us).sum() > 0.8


@pytest.mark.parametrize("kwargs", [
    dict(seed=-1), dict(seed=1.5), dict(size=(8, 8)), dict(size=(64,)),
    dict(params=SceneParams), dict(params="lunar"),
])
def test_bad_arguments(kwargs):
    args = dict(seed=0, size=(64, 64), params=None)
    args.update(kwargs)
    with pytest.raises(LscInputError):
        generate_scene(**args)


@pytest.mark.parametrize("kwargs", [
    dict(kind="snow"), dict(sun_elevation_deg=(40.0, 3.0)), dict(sun_elevation_deg=90.0),
    dict(exposure=0.0), dict(perspective=1.5), dict(min_pixels=0), dict(n_rocks=(1, 2, 3)),
])
def test_bad_params(kwargs):
    with pytest.raises(LscInputError):
        SceneParams(**kwargs)


@pytest.mark.parametrize("seed", [0, 1, 2, 5])
def test_perspective_masks_cover_every_labeled_pixel(seed):
    """Warped instance windows bound their pixels: no labeled pixel is lost in extraction."""
    from lsc.data.lunar.scene import _extract, _render

    p = SceneParams(perspective=1.0, sky=0.5, min_pixels=1)
    _, (ids, windows, hmat), _ = _render(seed, SIZE, p, labels=True)
    masks, _, _ = _extract(ids, windows, hmat, 1, *SIZE)
    assert np.array_equal(masks.any(axis=0), ids > 0)
    assert masks.sum() == (ids > 0).sum()


def test_identical_across_opencv_thread_counts():
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        one = generate_scene(13, SIZE)
        cv2.setNumThreads(max(2, before))
        many = generate_scene(13, SIZE)
    finally:
        cv2.setNumThreads(before)
    assert one.image.tobytes() == many.image.tobytes() and one.masks.tobytes() == many.masks.tobytes()
