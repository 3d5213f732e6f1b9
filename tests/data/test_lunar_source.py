"""LunarSource: calibration feeds for the compiler (FeedSource protocol)."""

from __future__ import annotations

import numpy as np
import pytest

from lsc.data.lunar import LunarSource, SceneParams, render_image, scene_spec
from lsc.data.lunar.splits import REGIMES, SPLIT_MIXTURES, regime, scene_seed
from lsc.errors import LscInputError
from lsc.passes.base import PassContext


def test_ids_and_feeds():
    src = LunarSource(5, (48, 64), seed=3)
    assert src.ids == [f"lunar-s3-{i:06d}" for i in range(5)] and len(src) == 5
    feeds = list(src.feeds())
    assert len(feeds) == 5 and len(list(src.feeds(limit=2))) == 2
    for i, f in enumerate(feeds):
        assert list(f) == ["images"]
        x = f["images"]
        assert x.shape == (1, 3, 48, 64) and x.dtype == np.float32
        assert 0.0 <= x.min() and x.max() <= 1.0
        assert np.array_equal(np.round(x[0].transpose(1, 2, 0) * 255).astype(np.uint8), src.image(i))
    again = list(LunarSource(5, (48, 64), seed=3).feeds())
    assert all(np.array_equal(a["images"], b["images"]) for a, b in zip(feeds, again))


def test_layout_input_name_and_pass_context():
    src = LunarSource(3, (32, 32), layout="NHWC", input_name="x")
    f = next(iter(src.feeds()))
    assert f["x"].shape == (1, 32, 32, 3)
    ctx = PassContext(fidelity_source=src, fidelity_samples=2)
    assert len(ctx.sample_feeds()) == 2


def test_image_is_calib_pool_scene():
    src = LunarSource(3, (40, 40), seed=2)
    s, name, params = scene_spec(2, "calib", 1)
    assert s == scene_seed(2, "calib", 1) and params is REGIMES[name]
    assert np.array_equal(src.image(1), render_image(s, (40, 40), params))
    with pytest.raises(IndexError):
        src.image(3)


def test_params_override_gives_degenerate_frames():
    black = LunarSource(2, (32, 32), params=SceneParams(kind="black"))
    assert all(not f["images"].any() for f in black.feeds())
    flat = next(iter(LunarSource(1, (32, 32), params=SceneParams(kind="flat")).feeds()))["images"]
    assert abs(float(flat.mean()) - 0.5) < 0.02 and float(flat.std()) < 0.01
    assert LunarSource(1, (32, 32), params=SceneParams(kind="flat")).spec(0)[1] == "custom"


def test_regimes_follow_mixtures():
    n = 2000
    for split in ("train", "calib"):
        names = [regime(0, split, i) for i in range(n)]
        for reg, weight in SPLIT_MIXTURES[split].items():
            assert abs(names.count(reg) / n - weight) < 0.04


def test_split_seed_ranges_disjoint():
    seeds = {split: {scene_seed(0, split, i) for i in (0, 1, 999_999)} for split in ("train", "val", "test", "calib")}
    allv = [s for v in seeds.values() for s in v]
    assert len(allv) == len(set(allv))
    assert scene_seed(1, "train", 0) > scene_seed(0, "calib", 999_999)
    with pytest.raises(LscInputError):
        scene_seed(0, "train", 1_000_000)


@pytest.mark.parametrize("kwargs", [
    dict(count=-1), dict(count=2.5), dict(layout="CHW"), dict(input_name=""), dict(size=(2, 2)),
    dict(seed=-1), dict(params="black"),
])
def test_bad_arguments(kwargs):
    args = dict(count=2, size=(32, 32))
    args.update(kwargs)
    with pytest.raises(LscInputError):
        LunarSource(**args)
