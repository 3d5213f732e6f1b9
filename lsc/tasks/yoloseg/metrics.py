"""COCO-style instance-mask metrics: mask mAP50-95, mask mAP50, mean IoU of matched instances.

Inputs: per image, ground truth ``(masks bool (K, H, W), classes (K,))`` and predictions
``Detections`` (masks (n, H, W), scores, classes) of the same frame size.

Rules (pycocotools ``COCOeval`` with ``iouType="segm"``, area range "all", maxDets 100;
``tests/tasks/yoloseg/test_metrics.py`` checks the numbers against pycocotools and
faster-coco-eval):

- IoU of two masks = |P & G| / |P | G| (0 when the union is empty); no crowd regions.
- Per image and class, predictions sorted by score (stable), the first 100 kept. For each
  IoU threshold t in 0.50:0.05:0.95, predictions in that order each take the unmatched
  ground truth of highest IoU >= t (on equal IoU, the later ground truth).
- Per class, all images' predictions sorted by score (stable, images in input order);
  cumulative TP/FP give recall = TP / n_gt and precision = TP / (TP + FP + eps); precision
  is made non-increasing from the right and sampled at the 101 recall points 0:0.01:1
  (the first point at or after each; 0 past the last).
- mAP50-95 = mean of those samples over thresholds, recall points and classes that have
  ground truth; mAP50 the same at t = 0.5 only. -1 when no class has ground truth.
- mean IoU = mean IoU of the (prediction, ground truth) pairs matched at t = 0.5.

Vectorized: IoUs of all (prediction, ground truth) pairs of a class in one matrix product;
matching handles all ten thresholds per prediction at once; accumulation is array cumsum,
reverse cumulative max and searchsorted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from lsc.errors import LscInputError
from lsc.tasks.yoloseg.detections import Detections

IOU_THRESHOLDS = np.linspace(0.5, 0.95, int(np.round((0.95 - 0.5) / 0.05)) + 1, endpoint=True)
RECALL_POINTS = np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1, endpoint=True)
MAX_DETS = 100


@dataclass(frozen=True)
class MaskMetrics:
    """Dataset-level mask metrics (see the module docstring for definitions)."""

    map50_95: float
    map50: float
    mean_iou: float
    num_images: int
    num_gt: int
    num_pred: int
    num_matched: int
    per_class_ap: dict[int, float] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "mask_map50_95": self.map50_95,
            "mask_map50": self.map50,
            "mean_matched_iou": self.mean_iou,
            "num_images": self.num_images,
            "num_gt": self.num_gt,
            "num_pred": self.num_pred,
            "num_matched_at_50": self.num_matched,
            "per_class_ap50_95": {str(k): v for k, v in sorted(self.per_class_ap.items())},
        }


def mask_iou(pred_masks: np.ndarray, gt_masks: np.ndarray) -> np.ndarray:
    """(n, K) float64 IoU of every predicted mask with every ground-truth mask."""
    n, K = pred_masks.shape[0], gt_masks.shape[0]
    if n == 0 or K == 0:
        return np.zeros((n, K), dtype=np.float64)
    P = pred_masks.reshape(n, -1)
    G = gt_masks.reshape(K, -1)
    # float32 sums of 0/1 are exact below 2**24 pixels; use float64 beyond that.
    ft = np.float32 if P.shape[1] < 2**24 else np.float64
    inter = (P.astype(ft) @ G.astype(ft).T).astype(np.float64)
    union = P.sum(axis=1, dtype=np.float64)[:, None] + G.sum(axis=1, dtype=np.float64)[None, :] - inter
    out = np.zeros((n, K), dtype=np.float64)
    np.divide(inter, union, out=out, where=union > 0)
    return out


def match_image_class(ious: np.ndarray, thresholds: np.ndarray = IOU_THRESHOLDS) -> tuple[np.ndarray, np.ndarray]:
    """COCO greedy matching of score-sorted predictions (rows of ``ious``) to ground truth.

    Returns ``matched`` (T, n) bool and ``gt_index`` (T, n) int64 (-1 when unmatched).
    """
    n, K = ious.shape
    T = thresholds.shape[0]
    matched = np.zeros((T, n), dtype=bool)
    gt_index = np.full((T, n), -1, dtype=np.int64)
    if n == 0 or K == 0:
        return matched, gt_index
    thr = np.minimum(thresholds, 1 - 1e-10)[:, None]
    gt_taken = np.zeros((T, K), dtype=bool)
    rows = np.arange(T)
    for d in range(n):
        row = ious[d][None, :]
        vals = np.where(~gt_taken & (row >= thr), row, -1.0)
        last = K - 1 - np.argmax(vals[:, ::-1], axis=1)  # the later ground truth on ties
        ok = vals[rows, last] >= 0.0
        matched[ok, d] = True
        gt_index[ok, d] = last[ok]
        gt_taken[rows[ok], last[ok]] = True
    return matched, gt_index


def _check_inputs(gts, preds) -> None:
    if len(gts) != len(preds):
        raise LscInputError(f"{len(gts)} ground-truth images but {len(preds)} prediction sets")
    for i, ((gm, gc), p) in enumerate(zip(gts, preds)):
        gm = np.asarray(gm)
        if gm.ndim != 3 or np.asarray(gc).reshape(-1).shape[0] != gm.shape[0]:
            raise LscInputError(f"image {i}: ground truth needs masks (K,H,W) and classes (K,), got {gm.shape}")
        if len(p) and p.masks.shape[1:] != gm.shape[1:]:
            raise LscInputError(f"image {i}: prediction masks {p.masks.shape[1:]} vs ground truth {gm.shape[1:]}")


def evaluate_masks(gts: Sequence[tuple[np.ndarray, np.ndarray]], preds: Sequence[Detections],
                   max_dets: int = MAX_DETS) -> MaskMetrics:
    """Mask mAP50-95, mAP50 and mean matched IoU over a dataset (see the module docstring)."""
    _check_inputs(gts, preds)
    T = IOU_THRESHOLDS.shape[0]
    per_class: dict[int, dict[str, list]] = {}
    matched_ious: list[np.ndarray] = []
    num_gt = num_pred = 0
    for (gm, gc), p in zip(gts, preds):
        gm = np.asarray(gm, dtype=bool)
        gc = np.asarray(gc, dtype=np.int64).reshape(-1)
        pc = np.asarray(p.classes, dtype=np.int64).reshape(-1)
        ps = np.asarray(p.scores, dtype=np.float64).reshape(-1)
        num_gt += gc.shape[0]
        num_pred += pc.shape[0]
        for c in np.union1d(gc, pc).tolist():
            g = np.flatnonzero(gc == c)
            d = np.flatnonzero(pc == c)
            d = d[np.argsort(-ps[d], kind="mergesort")][:max_dets]
            ious = mask_iou(np.asarray(p.masks[d], dtype=bool), gm[g])
            matched, gt_index = match_image_class(ious)
            entry = per_class.setdefault(int(c), {"scores": [], "matched": [], "ngt": 0})
            entry["scores"].append(ps[d])
            entry["matched"].append(matched)
            entry["ngt"] += g.shape[0]
            ok = matched[0]
            matched_ious.append(ious[np.flatnonzero(ok), gt_index[0, ok]])
    samples: list[np.ndarray] = []  # (T, R) per class with ground truth
    per_class_ap: dict[int, float] = {}
    for c in sorted(per_class):
        e = per_class[c]
        if e["ngt"] == 0:
            continue
        scores = np.concatenate(e["scores"])
        order = np.argsort(-scores, kind="mergesort")
        tps = np.concatenate(e["matched"], axis=1)[:, order]
        q = np.zeros((T, RECALL_POINTS.shape[0]), dtype=np.float64)
        nd = scores.shape[0]
        if nd:
            tp = np.cumsum(tps, axis=1).astype(float)
            fp = np.cumsum(~tps, axis=1).astype(float)
            rc = tp / e["ngt"]
            pr = tp / (fp + tp + np.spacing(1))
            pr = np.maximum.accumulate(pr[:, ::-1], axis=1)[:, ::-1]
            for t in range(T):
                inds = np.searchsorted(rc[t], RECALL_POINTS, side="left")
                valid = inds < nd
                q[t, valid] = pr[t, inds[valid]]
        samples.append(q)
        per_class_ap[c] = float(np.mean(q))
    if samples:
        s = np.stack(samples, axis=2)  # (T, R, K)
        map50_95, map50 = float(np.mean(s)), float(np.mean(s[0]))
    else:
        map50_95 = map50 = -1.0
    mi = np.concatenate(matched_ious) if matched_ious else np.zeros(0)
    return MaskMetrics(
        map50_95=map50_95, map50=map50, mean_iou=float(mi.mean()) if mi.size else 0.0,
        num_images=len(gts), num_gt=num_gt, num_pred=num_pred, num_matched=int(mi.size),
        per_class_ap=per_class_ap,
    )


def coco_eval_masks(gts, preds, backend: str = "pycocotools") -> dict[str, float]:
    """The same mAP50-95 / mAP50 from pycocotools or faster-coco-eval (the cross-check)."""
    from lsc.tasks.yoloseg.cocotools import coco_eval_masks as _impl

    return _impl(gts, preds, backend=backend)
