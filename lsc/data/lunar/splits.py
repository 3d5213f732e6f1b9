"""Seed ranges and illumination regimes of the dataset splits and the calibration pool.

Every image of a split is one scene seed::

    scene_seed(seed, split, i) = seed * 4 * SPAN + SPLIT_INDEX[split] * SPAN + i,   0 <= i < SPAN

so train / val / test / calib never share a scene, and the 'calib' pool (what
``LunarSource`` draws for ``lsc compile``) is disjoint from the evaluation splits.

Each image also draws an illumination *regime* (a SceneParams preset) from its split's
mixture, deterministically from ``default_rng([seed, SPLIT_INDEX[split], i])``. The
evaluation splits follow the deployment mixture; the calibration pool over-represents the
extremes (low sun, under/over exposure, high noise) so that *which* K images a calibration
method picks out of the pool changes the activation ranges it sees.
"""

from __future__ import annotations

import numpy as np

from lsc.data.lunar.scene import SceneParams
from lsc.errors import LscInputError

SPAN = 1_000_000
SPLIT_INDEX = {"train": 0, "val": 1, "test": 2, "calib": 3}

REGIMES: dict[str, SceneParams] = {
    "nominal": SceneParams(sun_elevation_deg=(10.0, 40.0), exposure=(0.7, 1.4),
                           noise_sigma=(0.001, 0.008)),
    "low_sun": SceneParams(sun_elevation_deg=(3.0, 10.0), exposure=(0.6, 1.5),
                           noise_sigma=(0.002, 0.012)),
    "dark": SceneParams(exposure=(0.12, 0.4), noise_sigma=(0.003, 0.02)),
    "bright": SceneParams(exposure=(1.4, 2.4), noise_sigma=(0.001, 0.008)),
    "noisy": SceneParams(exposure=(0.4, 1.2), noise_sigma=(0.02, 0.06), shot_noise=(2e-3, 6e-3)),
}

_EVAL_MIX = {"nominal": 0.5, "low_sun": 0.2, "dark": 0.1, "bright": 0.1, "noisy": 0.1}
SPLIT_MIXTURES: dict[str, dict[str, float]] = {
    "train": _EVAL_MIX, "val": _EVAL_MIX, "test": _EVAL_MIX,
    "calib": {"nominal": 0.3, "low_sun": 0.2, "dark": 0.2, "bright": 0.2, "noisy": 0.1},
}


def check_split(split: str) -> None:
    if split not in SPLIT_INDEX:
        raise LscInputError(f"unknown split {split!r}; expected one of {sorted(SPLIT_INDEX)}")


def scene_seed(seed: int, split: str, i: int) -> int:
    """The scene seed of image ``i`` of ``split`` in dataset ``seed`` (module docstring)."""
    check_split(split)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise LscInputError(f"seed must be a non-negative integer, got {seed!r}")
    if not 0 <= i < SPAN:
        raise LscInputError(f"image index {i} out of range [0, {SPAN}) for split {split!r}")
    return int(seed) * 4 * SPAN + SPLIT_INDEX[split] * SPAN + int(i)


def regime(seed: int, split: str, i: int) -> str:
    """The illumination regime of image ``i`` of ``split`` (drawn from its mixture)."""
    check_split(split)
    mix = SPLIT_MIXTURES[split]
    names = sorted(mix)
    cdf = np.cumsum([mix[n] for n in names])
    u = float(np.random.default_rng([int(seed), SPLIT_INDEX[split], int(i)]).random()) * cdf[-1]
    return names[min(int(np.searchsorted(cdf, u, side="right")), len(names) - 1)]


def scene_spec(seed: int, split: str, i: int) -> tuple[int, str, SceneParams]:
    """(scene seed, regime name, SceneParams) of image ``i`` of ``split``."""
    s = scene_seed(seed, split, i)
    name = regime(seed, split, i)
    return s, name, REGIMES[name]
