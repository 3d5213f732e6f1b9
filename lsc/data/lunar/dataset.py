"""Write the synthetic lunar rock/crater dataset in YOLO-seg and COCO instance formats.

Layout of ``out_dir``::

    images/<split>/<split>_<i:06d>.png        RGB frames
    labels/<split>/<split>_<i:06d>.txt        YOLO-seg: "cls x1 y1 x2 y2 ..." normalized polygons
    annotations/instances_<split>.json        COCO instances, RLE masks (pycocotools)
    dataset.yaml                              YOLO data file (root = the yaml's folder)
    manifest.json                             seeds, sizes, regimes, per-frame parameters, timing

YOLO polygons: one line per instance; the outer contour(s) and holes of the visible mask
(``cv2.findContours``, RETR_CCOMP) are chained into one polygon by zero-width bridges
from the first part's start point, each walked out and back (holes run opposite to outer
boundaries, so even-odd and non-zero fills both leave them open). Vertices are pixel
centres, ``((x + 0.5) / W, (y + 0.5) / H)``, so
``cv2.fillPoly(floor(v * (W, H)))`` -- what YOLO loaders do -- redraws the boundary pixels.

COCO: category ids are class + 1 (1 rock, 2 crater); ``bbox`` is [x, y, w, h] of the mask's
pixel extent, ``area`` its pixel count, ``segmentation`` its compressed RLE.

Determinism: every file is byte-identical for the same arguments except the
``generation_seconds`` entry of manifest.json. The directory is built beside ``out_dir``
and renamed into place at the end, so an interrupted run leaves nothing half-written.

Example::

    from lsc.data.lunar import write_dataset
    manifest = write_dataset("lunar-ds", {"train": 800, "val": 100, "test": 100, "calib": 200},
                             size=(640, 640), seed=0)
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections import Counter
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from lsc.data.lunar.scene import CLASS_NAMES, SceneParams, check_size, generate_scene
from lsc.data.lunar.splits import REGIMES, SPLIT_INDEX, SPLIT_MIXTURES, scene_spec, scene_seed
from lsc.errors import LscInputError

FORMATS = ("yolo", "coco")
DEFAULT_SPLITS = {"train": 800, "val": 100, "test": 100, "calib": 200}
SCHEMA_VERSION = 1


def mask_polygon(mask: np.ndarray, box=None) -> np.ndarray:
    """One polygon (N, 2) float64 in pixel-centre coordinates covering ``mask`` (doc above).

    ``box`` = (x1, y1, x2, y2), if given, must contain the mask; only that window is traced.
    Returns an empty (0, 2) array for an empty mask.
    """
    x1, y1 = 0, 0
    if box is not None:
        x1, y1, x2, y2 = (int(v) for v in box)
        mask = mask[y1:y2, x1:x2]
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE,
                                   offset=(x1, y1))
    parts = [c.reshape(-1, 2) for c in contours if len(c)]
    if not parts:
        return np.zeros((0, 2), dtype=np.float64)
    # star of bridges from the first part's start: each bridge is walked out and back
    hub = parts[0][:1]
    chain = [parts[0], hub]
    for p in parts[1:]:
        chain += [p, p[:1], hub]
    return np.concatenate(chain).astype(np.float64) + 0.5


def yolo_lines(masks: np.ndarray, classes: np.ndarray, boxes: np.ndarray | None = None
               ) -> list[str]:
    """YOLO-seg label lines of one image (``boxes``, xyxy mask extents, speed up tracing)."""
    h, w = masks.shape[1:]
    lines = []
    for k, (m, c) in enumerate(zip(masks, classes)):
        poly = mask_polygon(m, None if boxes is None else boxes[k])
        if len(poly) == 0:
            continue
        norm = poly / np.array([w, h], dtype=np.float64)
        lines.append(f"{int(c)} " + " ".join(map("{:.6f}".format, norm.ravel().tolist())))
    return lines


def _rle_encoder():
    try:
        from pycocotools import mask as mask_util
    except ImportError:
        raise LscInputError("COCO output needs pycocotools (pip install 'lsc[eval]')") from None
    return mask_util


def _fortran_masks(masks: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(H, W, K) uint8 Fortran-ordered copy of masks (K, H, W), transposing only the boxes.

    A Fortran (H, W, K) array has the memory of a C (K, W, H) one, so each mask's box is
    written transposed into a zeroed (K, W, H) buffer -- far cheaper than a full transpose.
    """
    k, h, w = masks.shape
    buf = np.zeros((k, w, h), dtype=np.uint8)
    for i, (x1, y1, x2, y2) in enumerate(np.asarray(boxes, dtype=np.int64)):
        buf[i, x1:x2, y1:y2] = masks[i, y1:y2, x1:x2].T
    return buf.transpose(2, 1, 0)


def coco_annotations(masks: np.ndarray, classes: np.ndarray, boxes: np.ndarray, image_id: int,
                     first_ann_id: int, mask_util) -> list[dict]:
    if len(masks) == 0:
        return []
    rles = mask_util.encode(_fortran_masks(masks, boxes))
    anns = []
    for k, (rle, c, b) in enumerate(zip(rles, classes, boxes)):
        x1, y1, x2, y2 = (float(v) for v in b)
        anns.append({
            "id": first_ann_id + k, "image_id": image_id, "category_id": int(c) + 1,
            "segmentation": {"size": [int(s) for s in rle["size"]], "counts": rle["counts"].decode("ascii")},
            "area": int(masks[k, int(y1):int(y2), int(x1):int(x2)].sum()),
            "bbox": [x1, y1, x2 - x1, y2 - y1], "iscrowd": 0,
        })
    return anns


def _check_args(out_dir, splits, formats, overwrite: bool):
    if splits is None:
        splits = dict(DEFAULT_SPLITS)
    if not isinstance(splits, dict) or not splits:
        raise LscInputError(f"splits must be a non-empty dict split -> count, got {splits!r}")
    for name, n in splits.items():
        if name not in SPLIT_INDEX:
            raise LscInputError(f"unknown split {name!r}; expected some of {sorted(SPLIT_INDEX)}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise LscInputError(f"split {name!r} count must be a non-negative integer, got {n!r}")
    formats = tuple(formats)
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise LscInputError(f"formats must be a non-empty subset of {FORMATS}, got {formats!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise LscInputError(f"output path {out} exists and is not a directory")
    if out.exists() and not overwrite and any(out.iterdir()):
        raise LscInputError(f"output directory {out} exists and is not empty (pass overwrite=True)")
    return out, {k: int(v) for k, v in splits.items()}, formats


def _write_yaml(path: Path, splits: dict[str, int]) -> None:
    lines = ["# Synthetic lunar rock/crater instance segmentation (lsc.data.lunar).",
             "# No 'path' key: the dataset root is this file's folder."]
    for name in ("train", "val", "test", "calib"):
        if name in splits:
            lines.append(f"{name}: images/{name}")
    lines.append("names:")
    lines += [f"  {i}: {n}" for i, n in enumerate(CLASS_NAMES)]
    path.write_text("\n".join(lines) + "\n")


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def write_dataset(out_dir, splits: dict[str, int] | None = None, size: tuple[int, int] = (640, 640),
                  seed: int = 0, formats=FORMATS, overwrite: bool = False,
                  log: Callable[[str], None] | None = None) -> dict:
    """Render and write the splits (default ``DEFAULT_SPLITS``); returns the manifest.

    ``overwrite=True`` replaces an existing non-empty ``out_dir`` (only once the new one is
    complete). Raises LscInputError on bad arguments.
    """
    size = check_size(size)
    h, w = size
    out, splits, formats = _check_args(out_dir, splits, formats, overwrite)
    for name, n in splits.items():
        if n:
            scene_seed(seed, name, n - 1)  # validates seed and range
    mask_util = _rle_encoder() if "coco" in formats else None
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    t_all = time.perf_counter()
    manifest = {
        "schema_version": SCHEMA_VERSION, "generator": "lsc.data.lunar", "seed": int(seed),
        "size": [h, w], "formats": list(formats), "classes": list(CLASS_NAMES),
        "scene_seed_rule": "seed * 4000000 + split_index * 1000000 + i",
        "split_index": dict(SPLIT_INDEX), "default_params": SceneParams().to_dict(),
        "regimes": {k: v.to_dict() for k, v in REGIMES.items()},
        "split_mixtures": {k: SPLIT_MIXTURES[k] for k in splits},
        "splits": {}, "generation_seconds": {},
    }
    try:
        for split, n in splits.items():
            t0 = time.perf_counter()
            (tmp / "images" / split).mkdir(parents=True)
            if "yolo" in formats:
                (tmp / "labels" / split).mkdir(parents=True)
            frames, images, anns = [], [], []
            counts: Counter = Counter()
            for i in range(n):
                s, reg, params = scene_spec(seed, split, i)
                sc = generate_scene(s, size, params)
                stem = f"{split}_{i:06d}"
                cv2.imwrite(str(tmp / "images" / split / f"{stem}.png"), sc.image[..., ::-1])
                if "yolo" in formats:
                    lines = yolo_lines(sc.masks, sc.classes, sc.boxes)
                    (tmp / "labels" / split / f"{stem}.txt").write_text(
                        "".join(line + "\n" for line in lines))
                if mask_util is not None:
                    images.append({"id": i + 1, "file_name": f"{stem}.png", "width": w, "height": h,
                                   "scene_seed": s, "regime": reg})
                    anns += coco_annotations(sc.masks, sc.classes, sc.boxes, i + 1, len(anns) + 1,
                                             mask_util)
                counts.update(CLASS_NAMES[c] for c in sc.classes)
                m = sc.meta
                frames.append({"file": f"images/{split}/{stem}.png", "scene_seed": s, "regime": reg,
                               **{k: m[k] for k in ("sun_elevation_deg", "sun_azimuth_deg", "exposure",
                                                    "noise_sigma", "perspective", "n_instances")}})
                if log is not None and (i + 1) % 100 == 0:
                    log(f"{split}: {i + 1}/{n}")
            if mask_util is not None:
                (tmp / "annotations").mkdir(exist_ok=True)
                _write_json(tmp / "annotations" / f"instances_{split}.json", {
                    "info": {"description": "lsc synthetic lunar rocks and craters",
                             "split": split, "seed": int(seed)},
                    "images": images, "annotations": anns,
                    "categories": [{"id": i + 1, "name": nm, "supercategory": "hazard"}
                                   for i, nm in enumerate(CLASS_NAMES)],
                })
            manifest["splits"][split] = {
                "count": n,
                "scene_seeds": [scene_seed(seed, split, 0), scene_seed(seed, split, n - 1)] if n else [],
                "regimes": dict(sorted(Counter(f["regime"] for f in frames).items())),
                "instances": {c: counts.get(c, 0) for c in CLASS_NAMES}, "frames": frames,
            }
            manifest["generation_seconds"][split] = round(time.perf_counter() - t0, 3)
        manifest["generation_seconds"]["total"] = round(time.perf_counter() - t_all, 3)
        if "yolo" in formats:
            _write_yaml(tmp / "dataset.yaml", splits)
        _write_json(tmp / "manifest.json", manifest)
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest
