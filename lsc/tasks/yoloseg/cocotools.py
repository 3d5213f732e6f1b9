"""Mask mAP through pycocotools or faster-coco-eval, for cross-checking ``metrics.py``.

Builds an in-memory COCO dataset: image i -> id i+1, class c -> category id c+1, every
ground-truth mask an RLE annotation (iscrowd 0, area = pixel count, ids from 1 in input
order), every prediction a result with its score (the library sets its area to the mask's
pixel count); runs ``COCOeval(..., "segm")``.

- Without ``area_range``: the default parameters; ``stats[0]`` (AP@[.5:.95], area all,
  maxDets 100) and ``stats[1]`` (AP@.5).
- With ``area_range=(lo, hi)``: ``params.areaRng = [[lo, hi]]`` (the library's closed
  range test) and ``params.areaRngLbl = ["range"]``; the figures are read from
  ``eval["precision"]`` (T, R, K, A, M) at that range and maxDets 100 the way COCO's
  ``summarize`` does it: mean of the entries > -1, -1 when there are none.

Both also return ``per_class_ap`` {class: mean of that category's precision entries},
for the categories that have ground truth in the range (entries > -1).
"""

from __future__ import annotations

import contextlib
import io

import numpy as np

from lsc.errors import LscInputError

MAX_DETS = 100


def _api(backend: str):
    if backend == "pycocotools":
        from pycocotools import mask as mask_util
        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval

        return mask_util, COCO, COCOeval
    if backend == "faster_coco_eval":
        from faster_coco_eval import COCO, COCOeval_faster
        from faster_coco_eval.core import mask as mask_util

        return mask_util, COCO, COCOeval_faster
    raise LscInputError(f"unknown COCO backend {backend!r} (pycocotools or faster_coco_eval)")


def _mean_valid(s: np.ndarray) -> float:
    v = s[s > -1]
    return float(np.mean(v)) if v.size else -1.0


def coco_eval_masks(gts, preds, backend: str = "pycocotools",
                    area_range: tuple[float, float] | None = None) -> dict:
    """{"mask_map50_95", "mask_map50", "per_class_ap"} computed by the chosen library."""
    mask_util, COCO, COCOeval = _api(backend)
    lo, hi = (0.0, 1e5**2) if area_range is None else (float(area_range[0]), float(area_range[1]))

    def rle(m):
        r = mask_util.encode(np.asfortranarray(np.asarray(m, dtype=np.uint8)))
        return r

    images, anns, dets, cats = [], [], [], set()
    for i, ((gm, gc), p) in enumerate(zip(gts, preds)):
        gm = np.asarray(gm, dtype=bool)
        H, W = gm.shape[1:]
        images.append({"id": i + 1, "height": int(H), "width": int(W)})
        for m, c in zip(gm, np.asarray(gc).reshape(-1).tolist()):
            r = rle(m)
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": int(c) + 1, "segmentation": r,
                         "area": float(m.sum()), "bbox": [float(v) for v in mask_util.toBbox(r)], "iscrowd": 0})
            cats.add(int(c))
        for m, c, s in zip(p.masks, np.asarray(p.classes).tolist(), np.asarray(p.scores, dtype=np.float64).tolist()):
            dets.append({"image_id": i + 1, "category_id": int(c) + 1, "segmentation": rle(m), "score": float(s)})
            cats.add(int(c))
    # The libraries cannot load an empty result list: answer those cases by the definition.
    in_range = sorted({a["category_id"] - 1 for a in anns if lo <= a["area"] <= hi})
    if not in_range:
        return {"mask_map50_95": -1.0, "mask_map50": -1.0, "per_class_ap": {}}
    if not dets:
        return {"mask_map50_95": 0.0, "mask_map50": 0.0, "per_class_ap": dict.fromkeys(in_range, 0.0)}
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": c + 1, "name": str(c)} for c in sorted(cats)]}
        gt.createIndex()
        dt = gt.loadRes(dets)
        ev = COCOeval(gt, dt, "segm")
        if area_range is not None:
            ev.params.areaRng = [[lo, hi]]
            ev.params.areaRngLbl = ["range"]
        ev.evaluate()
        ev.accumulate()
        if area_range is None:
            ev.summarize()
    prec = np.asarray(ev.eval["precision"])
    aind = 0 if area_range is not None else list(ev.params.areaRngLbl).index("all")
    s = prec[:, :, :, aind, list(ev.params.maxDets).index(MAX_DETS)]  # (T, R, K)
    per_class = {int(cid) - 1: _mean_valid(s[:, :, k]) for k, cid in enumerate(ev.params.catIds)}
    per_class = {c: v for c, v in per_class.items() if v > -1}
    if area_range is None:
        return {"mask_map50_95": float(ev.stats[0]), "mask_map50": float(ev.stats[1]), "per_class_ap": per_class}
    return {"mask_map50_95": _mean_valid(s), "mask_map50": _mean_valid(s[0]), "per_class_ap": per_class}
