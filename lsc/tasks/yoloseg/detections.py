"""The result type of YOLO-seg post-processing: one frame's detections.

``Detections`` holds arrays of equal length ``n`` (the kept detections, best score first):

- ``boxes``   (n, 4) float32, ``x1, y1, x2, y2`` in input pixels;
- ``scores``  (n,) float32, the winning class score (already a probability);
- ``classes`` (n,) int64, the winning class index;
- ``masks``   (n, H, W) bool, the instance masks at input resolution.

The post-processor returns views into buffers it reuses on the next frame; ``copy()``
gives arrays the caller owns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lsc.errors import LscInputError


@dataclass(frozen=True, slots=True)
class Detections:
    """One frame's detections (see the module docstring for shapes and dtypes)."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    masks: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def copy(self) -> "Detections":
        """Owned, contiguous copies of every array (safe to keep across frames)."""
        return Detections(
            boxes=np.array(self.boxes, dtype=np.float32, order="C"),
            scores=np.array(self.scores, dtype=np.float32, order="C"),
            classes=np.array(self.classes, dtype=np.int64, order="C"),
            masks=np.array(self.masks, dtype=bool, order="C"),
        )

    @staticmethod
    def from_arrays(boxes, scores, classes, masks) -> "Detections":
        """Build (and check) detections from any array-likes, e.g. another model's output."""
        boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
        scores = np.asarray(scores, dtype=np.float32).reshape(-1)
        classes = np.asarray(classes, dtype=np.int64).reshape(-1)
        masks = np.asarray(masks, dtype=bool)
        n = scores.shape[0]
        if masks.ndim != 3 or boxes.shape[0] != n or classes.shape[0] != n or masks.shape[0] != n:
            raise LscInputError(
                f"detections need n boxes (n,4), scores (n,), classes (n,), masks (n,H,W); got "
                f"{boxes.shape}, {scores.shape}, {classes.shape}, {masks.shape}"
            )
        return Detections(boxes, scores, classes, masks)
