"""Training data: synthetic lunar scenes by seed range, on-disk YOLO-seg folders, collation.

A ``Sample`` is one frame: ``image`` uint8 (H, W, 3) RGB, ``classes`` (K,) int64, ``boxes``
(K, 4) float32 xyxy pixel edges of the mask extents, ``masks`` (K, H, W) bool.

- ``LunarScenes(split, count, imgsz, seed)``: image i is image i of ``split`` of
  ``lsc.data.lunar.write_dataset(..., seed=seed, size=(imgsz, imgsz))`` (same scene seed and
  regime: ``scene_spec``), rendered on first use and kept (masks bit-packed: a 256² frame
  with 20 instances holds ~0.35 MB).
- ``YoloSegFolder(root, split, imgsz)``: ``images/<split>/*.png`` with
  ``labels/<split>/*.txt`` polygons ("cls x1 y1 ..." normalized), rasterized the way the
  writer documents (``cv2.fillPoly`` of ⌊v · (W, H)⌋), at the folder's own size resized
  to imgsz (image INTER_AREA, polygons scaled before rasterizing).
- ``TrainSet(source, augment, seed)``: per (seed, epoch, index) a deterministic
  augmentation — horizontal flip with p = 0.5, exposure gain g = exp(U(-ln 1.6, ln 1.6))
  applied as x ↦ 255·((x/255)^2.2 · g)^(1/2.2) (a gain on the approximately linear
  signal), then a brightness offset U(-12, 12) grey levels, clipped to [0, 255]. Set the
  epoch with ``set_epoch``. Without ``augment`` the sample passes through unchanged.
- ``collate(items) -> Batch``: images float32 (B, 3, H, W) in [0, 1] (what LunarSource and
  the exported model expect), targets padded to M = max K; masks at prototype resolution
  (H/4, W/4) as area fractions (4 × 4 mean pooling), the loss's soft targets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from lsc.data.lunar import generate_scene, scene_spec
from lsc.errors import LscInputError

MASK_RATIO = 4


@dataclass
class Sample:
    image: np.ndarray
    classes: np.ndarray
    boxes: np.ndarray
    masks: np.ndarray


@dataclass
class Batch:
    images: torch.Tensor      # (B, 3, H, W) float32 [0, 1]
    cls: torch.Tensor         # (B, M) int64
    boxes: torch.Tensor       # (B, M, 4) float32 xyxy pixels
    valid: torch.Tensor       # (B, M) bool
    masks: torch.Tensor       # (B, M, H/4, W/4) float32 area fractions


def check_imgsz(imgsz: int) -> int:
    if isinstance(imgsz, bool) or not isinstance(imgsz, (int, np.integer)) or imgsz < 32 or imgsz % 32:
        raise LscInputError(f"imgsz must be a positive multiple of 32, got {imgsz!r}")
    return int(imgsz)


class _Packed:
    """A Sample with its masks bit-packed (memory of the scene cache)."""

    def __init__(self, s: Sample):
        self.image, self.classes, self.boxes = s.image, s.classes, s.boxes
        self.shape = s.masks.shape
        self.bits = np.packbits(s.masks.reshape(-1))

    def unpack(self) -> Sample:
        n = int(np.prod(self.shape))
        masks = np.unpackbits(self.bits, count=n).astype(bool).reshape(self.shape)
        return Sample(self.image, self.classes, self.boxes, masks)


class LunarScenes:
    """``count`` frames of ``split`` of the synthetic lunar dataset ``seed`` at imgsz² (docstring)."""

    def __init__(self, split: str, count: int, imgsz: int, seed: int = 0, cache: bool = True):
        self.imgsz = check_imgsz(imgsz)
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise LscInputError(f"image count must be a positive integer, got {count!r}")
        scene_spec(seed, split, int(count) - 1)  # validates split, seed and range
        self.split, self.count, self.seed, self.cache = split, int(count), int(seed), cache
        self._store: dict[int, _Packed] = {}

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> Sample:
        if not 0 <= i < self.count:
            raise IndexError(f"frame {i} out of range [0, {self.count})")
        if i in self._store:
            return self._store[i].unpack()
        s, _, params = scene_spec(self.seed, self.split, i)
        sc = generate_scene(s, (self.imgsz, self.imgsz), params)
        sample = Sample(sc.image, sc.classes.astype(np.int64), sc.boxes.astype(np.float32), sc.masks)
        if self.cache:
            self._store[i] = _Packed(sample)
        return sample


def _mask_box(m: np.ndarray) -> tuple[float, float, float, float]:
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    return float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1)


class YoloSegFolder:
    """Frames of ``<root>/images/<split>`` with their YOLO-seg labels, at imgsz² (docstring)."""

    def __init__(self, root, split: str, imgsz: int):
        self.imgsz = check_imgsz(imgsz)
        root = Path(root)
        img_dir, lab_dir = root / "images" / split, root / "labels" / split
        if not img_dir.is_dir():
            raise LscInputError(f"no image folder {img_dir}")
        self.images = sorted(img_dir.glob("*.png")) + sorted(img_dir.glob("*.jpg"))
        if not self.images:
            raise LscInputError(f"no .png/.jpg images in {img_dir}")
        self.labels = [lab_dir / (p.stem + ".txt") for p in self.images]

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> Sample:
        bgr = cv2.imread(str(self.images[i]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise LscInputError(f"cannot read image {self.images[i]}")
        n = self.imgsz
        if bgr.shape[:2] != (n, n):
            bgr = cv2.resize(bgr, (n, n), interpolation=cv2.INTER_AREA)
        image = np.ascontiguousarray(bgr[..., ::-1])
        classes, masks, boxes = [], [], []
        path = self.labels[i]
        lines = path.read_text().splitlines() if path.exists() else []
        for ln, line in enumerate(lines, 1):
            parts = line.split()
            if not parts:
                continue
            vals = np.asarray(parts[1:], dtype=np.float64)
            if vals.size < 6 or vals.size % 2:
                raise LscInputError(f"{path}:{ln}: a polygon needs >= 3 (x, y) pairs")
            pts = np.floor(vals.reshape(-1, 2) * n).astype(np.int32)
            m = np.zeros((n, n), dtype=np.uint8)
            cv2.fillPoly(m, [pts], 1)
            if not m.any():
                continue
            classes.append(int(parts[0]))
            masks.append(m.astype(bool))
            boxes.append(_mask_box(masks[-1]))
        return Sample(image, np.asarray(classes, dtype=np.int64),
                      np.asarray(boxes, dtype=np.float32).reshape(-1, 4),
                      np.stack(masks) if masks else np.zeros((0, n, n), dtype=bool))


class TrainSet:
    """Seeded augmentation over a source of Samples (module docstring)."""

    MAX_GAIN = 1.6
    MAX_OFFSET = 12.0

    def __init__(self, source, augment: bool = True, seed: int = 0):
        self.source, self.augment, self.seed, self.epoch = source, augment, int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> Sample:
        s = self.source[i]
        if not self.augment:
            return s
        rng = np.random.default_rng([self.seed, self.epoch, int(i)])
        flip, u_gain, u_off = rng.random(3)
        image, masks, boxes = s.image, s.masks, s.boxes.copy()
        if flip < 0.5:
            w = image.shape[1]
            image, masks = image[:, ::-1], masks[:, :, ::-1]
            boxes[:, [0, 2]] = w - s.boxes[:, [2, 0]]
        gain = float(np.exp((2 * u_gain - 1) * np.log(self.MAX_GAIN)))
        offset = (2 * u_off - 1) * self.MAX_OFFSET
        x = image.astype(np.float32) / 255.0
        x = np.power(np.power(x, 2.2) * gain, 1 / 2.2) * 255.0 + offset
        image = np.clip(np.rint(x), 0, 255).astype(np.uint8)
        return Sample(np.ascontiguousarray(image), s.classes, boxes, np.ascontiguousarray(masks))


def proto_masks(masks: np.ndarray, ratio: int = MASK_RATIO) -> np.ndarray:
    """(K, H, W) bool → (K, H/ratio, W/ratio) float32 area fractions."""
    k, h, w = masks.shape
    return masks.reshape(k, h // ratio, ratio, w // ratio, ratio).mean((2, 4), dtype=np.float32)


def collate(samples: list[Sample]) -> Batch:
    """Stack images, pad targets to the batch's max instance count (module docstring)."""
    B = len(samples)
    H, W = samples[0].image.shape[:2]
    M = max((len(s.classes) for s in samples), default=0)
    images = np.stack([s.image for s in samples]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    cls = np.zeros((B, M), dtype=np.int64)
    boxes = np.zeros((B, M, 4), dtype=np.float32)
    valid = np.zeros((B, M), dtype=bool)
    masks = np.zeros((B, M, H // MASK_RATIO, W // MASK_RATIO), dtype=np.float32)
    for b, s in enumerate(samples):
        k = len(s.classes)
        if s.image.shape[:2] != (H, W):
            raise LscInputError(f"batch mixes image sizes {(H, W)} and {s.image.shape[:2]}")
        cls[b, :k], boxes[b, :k], valid[b, :k] = s.classes, s.boxes, True
        if k:
            masks[b, :k] = proto_masks(s.masks)
    return Batch(torch.from_numpy(np.ascontiguousarray(images)), torch.from_numpy(cls),
                 torch.from_numpy(boxes), torch.from_numpy(valid), torch.from_numpy(masks))
