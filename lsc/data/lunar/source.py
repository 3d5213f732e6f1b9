"""``LunarSource``: synthetic lunar frames as calibration feeds (the FeedSource protocol).

Image i of ``LunarSource(count, size, seed)`` is image i of the 'calib' pool of
``write_dataset(..., seed=seed, size=size)`` (same scene seed, same regime, byte-identical
pixels), so a compile calibrated on the built-in source can be reproduced from files.
Frames are rendered on demand without labels (``render_image``) and not cached: memory
stays flat however large ``count`` is.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from lsc.data.lunar.scene import SceneParams, check_size, render_image
from lsc.data.lunar.splits import scene_spec
from lsc.errors import LscInputError

LAYOUTS = ("NCHW", "NHWC")


class LunarSource:
    """``count`` deterministic calibration frames of ``size`` = (H, W).

    ``feeds()`` yields ``{input_name: float32 array}`` of shape (1, 3, H, W) for 'NCHW' or
    (1, H, W, 3) for 'NHWC', RGB scaled to [0, 1]. ``params`` replaces the calib pool's
    regime mixture for every frame (e.g. ``SceneParams(kind='black')`` for degenerate
    calibration tests); the scene seeds stay those of the pool.

    >>> src = LunarSource(4, (64, 64))
    >>> src.ids[1], next(iter(src.feeds(1)))["images"].shape
    ('lunar-s0-000001', (1, 3, 64, 64))
    """

    def __init__(self, count: int, size: tuple[int, int] = (640, 640), seed: int = 0,
                 layout: str = "NCHW", input_name: str = "images",
                 params: SceneParams | None = None):
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
            raise LscInputError(f"LunarSource count must be a non-negative integer, got {count!r}")
        if layout not in LAYOUTS:
            raise LscInputError(f"LunarSource layout must be one of {LAYOUTS}, got {layout!r}")
        if not isinstance(input_name, str) or not input_name:
            raise LscInputError(f"LunarSource input_name must be a non-empty string, got {input_name!r}")
        self.count = int(count)
        self.size = check_size(size)
        self.seed = seed
        self.layout = layout
        self.input_name = input_name
        if params is not None and not isinstance(params, SceneParams):
            raise LscInputError(f"LunarSource params must be a SceneParams, got {type(params).__name__}")
        self.params = params
        scene_spec(seed, "calib", 0)  # validates the seed
        self.ids = [f"lunar-s{seed}-{i:06d}" for i in range(self.count)]

    def __len__(self) -> int:
        return self.count

    def spec(self, i: int):
        """(scene seed, regime, SceneParams) of frame ``i`` (regime 'custom' with ``params``)."""
        if not 0 <= i < self.count:
            raise IndexError(f"LunarSource frame {i} out of range [0, {self.count})")
        s, name, params = scene_spec(self.seed, "calib", i)
        if self.params is not None:
            return s, "custom", self.params
        return s, name, params

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as uint8 RGB (H, W, 3)."""
        s, _, params = self.spec(i)
        return render_image(s, self.size, params)

    def feed(self, i: int) -> dict[str, np.ndarray]:
        img = self.image(i).astype(np.float32)
        img *= np.float32(1.0 / 255.0)
        x = img.transpose(2, 0, 1) if self.layout == "NCHW" else img
        return {self.input_name: np.ascontiguousarray(x[None])}

    def feeds(self, limit: int | None = None) -> Iterator[dict[str, np.ndarray]]:
        n = self.count if limit is None else max(0, min(int(limit), self.count))
        for i in range(n):
            yield self.feed(i)
