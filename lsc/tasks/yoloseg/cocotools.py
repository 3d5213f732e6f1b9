"""Mask mAP through pycocotools or faster-coco-eval, for cross-checking ``metrics.py``.

Builds an in-memory COCO dataset: image i -> id i+1, class c -> category id c+1, every
ground-truth mask an RLE annotation (iscrowd 0, area = pixel count, ids from 1 in input
order), every prediction a result with its score; runs ``COCOeval(..., "segm")`` and reads
``stats[0]`` (AP@[.5:.95], area all, maxDets 100) and ``stats[1]`` (AP@.5).
"""

from __future__ import annotations

import contextlib
import io

import numpy as np

from lsc.errors import LscInputError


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


def coco_eval_masks(gts, preds, backend: str = "pycocotools") -> dict[str, float]:
    """{"mask_map50_95", "mask_map50"} computed by the chosen library."""
    mask_util, COCO, COCOeval = _api(backend)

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
    if not anns:
        return {"mask_map50_95": -1.0, "mask_map50": -1.0}
    if not dets:
        return {"mask_map50_95": 0.0, "mask_map50": 0.0}
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": c + 1, "name": str(c)} for c in sorted(cats)]}
        gt.createIndex()
        dt = gt.loadRes(dets)
        ev = COCOeval(gt, dt, "segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return {"mask_map50_95": float(ev.stats[0]), "mask_map50": float(ev.stats[1])}
