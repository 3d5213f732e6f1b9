"""Synthetic lunar scenes: rocks and craters under a low sun (see docs/lunar-data.md).

Public API:

- ``generate_scene(seed, size=(H, W), params=None) -> Scene`` -- image + instance labels.
- ``render_image(seed, size, params)`` -- the same image without labels (faster).
- ``SceneParams`` -- parameter distributions (``kind='black'|'flat'`` for degenerate frames).
- ``LunarSource(count, size, seed, layout, input_name)`` -- calibration feeds (FeedSource).
- ``write_dataset(out_dir, splits, size, seed, formats)`` -- YOLO-seg + COCO dataset writer.

>>> from lsc.data.lunar import generate_scene
>>> scene = generate_scene(3, (128, 160))
>>> scene.image.shape, scene.masks.shape[0] == len(scene.classes) == len(scene.boxes)
((128, 160, 3), True)
"""

from lsc.data.lunar.dataset import DEFAULT_SPLITS, mask_polygon, write_dataset, yolo_lines
from lsc.data.lunar.scene import CLASS_NAMES, CRATER, ROCK, Scene, SceneParams, generate_scene, render_image
from lsc.data.lunar.source import LunarSource
from lsc.data.lunar.splits import REGIMES, SPLIT_MIXTURES, regime, scene_seed, scene_spec

__all__ = [
    "CLASS_NAMES", "CRATER", "DEFAULT_SPLITS", "LunarSource", "REGIMES", "ROCK", "SPLIT_MIXTURES",
    "Scene", "SceneParams", "generate_scene", "mask_polygon", "regime", "render_image",
    "scene_seed", "scene_spec", "write_dataset", "yolo_lines",
]
