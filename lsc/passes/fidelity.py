"""Fidelity where it matters for YOLO heads: per head branch and at the task level.

Shared by the legalizing passes that report how a rewrite changes a YOLO model
(``silu-to-hardswish``, ``attention-to-projection``). A whole-output cosine hides damage: in
a YOLOv8 ``output0`` the box rows (input pixels, hundreds) dominate the norm, so a class-score
error that flips detections barely moves it. This module splits the outputs into the head's
branches and compares detections after decode and NMS.

- ``yolo_layout`` / ``branches`` / ``YoloLayout`` (re-exported from
  ``lsc.tasks.yoloseg.layout``): which outputs and rows hold the boxes, class scores, mask
  coefficients and prototypes.
- ``Agreement``: streaming cosine, relative L2 and R² (around the reference's mean) per key.
- ``DetectionAgreement``: both models' outputs decoded (conf > 0.25 on the best class,
  ultralytics' ``max_nms`` cap, class-aware greedy NMS at IoU 0.7, at most 100 kept; masks
  through ``YoloSegPostprocessor`` for segmentation) and matched per image greedily by box
  IoU ≥ ``MATCH_IOU`` with the same class: counts, agreement F1 = 2·matched / (n_ref +
  n_new), mean box IoU and, for segmentation, mean mask IoU of the matched pairs.
- ``compare(refs, news, layout, input_hw)``: the per-branch and the task figures of lists
  of per-feed outputs, in one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lsc.tasks.yoloseg.layout import YoloLayout, branches, yolo_layout  # noqa: F401 (re-exported)

MATCH_IOU = 0.5
CONF_THRES = 0.25
NMS_IOU = 0.7
MAX_DET = 100


class Agreement:
    """Streaming cosine / rel. L2 / R² of candidate vs reference arrays, per key (float64)."""

    def __init__(self):
        self.acc: dict[str, np.ndarray] = {}

    def add(self, key: str, ref: np.ndarray, new: np.ndarray) -> None:
        r = np.asarray(ref, np.float64).ravel()
        c = np.asarray(new, np.float64).ravel()
        d = c - r
        v = np.array([r.size, r.sum(), r @ r, c @ c, r @ c, d @ d])
        self.acc[key] = self.acc.get(key, 0.0) + v

    def result(self) -> dict[str, dict[str, float]]:
        out = {}
        for k, (n, sr, rr, cc, rc, dd) in self.acc.items():
            sst = rr - sr * sr / n if n else 0.0
            out[k] = {"cosine": float(rc / np.sqrt(rr * cc)) if rr > 0 and cc > 0 else float(rr == cc),
                      "rel_l2": float(np.sqrt(dd / rr)) if rr > 0 else float(np.sqrt(dd)),
                      "r2": float(1 - dd / sst) if sst > 0 else float(dd == 0)}
        return out


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes (n, 4) × (m, 4) → (n, m); 0 where the union is empty."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(2)
    area = lambda x: np.clip(x[:, 2:] - x[:, :2], 0, None).prod(1)  # noqa: E731
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


@dataclass(frozen=True)
class _Dets:
    boxes: np.ndarray       # (n, 4) xyxy
    classes: np.ndarray     # (n,)
    masks: np.ndarray | None


def _detect(o0: np.ndarray, nc: int, conf: float, iou: float) -> _Dets:
    """Detector decode (no masks): best class per anchor, conf > ``conf``, at most
    ``MAX_NMS`` candidates by score, class-aware greedy NMS, at most ``MAX_DET`` kept."""
    from lsc.tasks.yoloseg import nms_indices
    from lsc.tasks.yoloseg.postprocess import MAX_NMS

    pred = np.asarray(o0, np.float32)[0]
    scores = pred[4:4 + nc]
    best = scores.max(axis=0)
    cand = np.flatnonzero(best > np.float32(conf))
    cand = cand[np.argsort(-best[cand], kind="stable")][:MAX_NMS]
    cx, cy, w, h = pred[:4, cand]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    classes = scores[:, cand].argmax(axis=0)
    keep = nms_indices(boxes, best[cand], classes, iou, max_det=MAX_DET)
    return _Dets(boxes[keep], classes[keep], None)


class DetectionAgreement:
    """Both models' outputs through YOLOv8 post-processing; detections matched per image
    greedily by box IoU (>= MATCH_IOU, same class)."""

    def __init__(self, layout: YoloLayout, input_hw: tuple[int, int], proto_hw=None,
                 anchors: int | None = None, conf: float = CONF_THRES, iou: float = NMS_IOU):
        self.layout = layout
        self.post = None
        if layout.proto is not None:
            from lsc.tasks.yoloseg.postprocess import YoloSegPostprocessor

            self.post = YoloSegPostprocessor(tuple(input_hw), layout.nc, layout.nm,
                                             proto_hw=tuple(proto_hw), num_anchors=anchors,
                                             conf_thres=conf, iou_thres=iou, max_det=MAX_DET)
        self.conf, self.iou = conf, iou
        self.images = self.n_ref = self.n_new = self.matched = 0
        self.box_ious: list[float] = []
        self.mask_ious: list[float] = []

    def _decode(self, out: dict[str, np.ndarray]) -> _Dets:
        lay = self.layout
        if self.post is None:
            return _detect(out[lay.output0], lay.nc, self.conf, self.iou)
        d = self.post(out[lay.output0], out[lay.proto]).copy()
        return _Dets(d.boxes, d.classes, d.masks)

    def add(self, ref: dict[str, np.ndarray], new: dict[str, np.ndarray]) -> None:
        dr, dc = self._decode(ref), self._decode(new)
        self.images += 1
        self.n_ref += len(dr.classes)
        self.n_new += len(dc.classes)
        if not len(dr.classes) or not len(dc.classes):
            return
        ious = box_iou(dr.boxes, dc.boxes)
        ious[dr.classes[:, None] != dc.classes[None, :]] = 0.0
        used_r, used_c = set(), set()
        for flat in np.argsort(-ious, axis=None, kind="stable"):
            i, j = divmod(int(flat), ious.shape[1])
            if ious[i, j] < MATCH_IOU:
                break
            if i in used_r or j in used_c:
                continue
            used_r.add(i)
            used_c.add(j)
            self.box_ious.append(float(ious[i, j]))
            if dr.masks is not None:
                a, b = dr.masks[i], dc.masks[j]
                union = np.logical_or(a, b).sum()
                self.mask_ious.append(float(np.logical_and(a, b).sum() / union) if union else 1.0)
        self.matched += len(used_r)

    def result(self) -> dict[str, Any]:
        total = self.n_ref + self.n_new
        return {"images": self.images, "conf_thres": self.conf, "iou_thres": self.iou,
                "match_iou": MATCH_IOU, "detections_original": self.n_ref,
                "detections_replaced": self.n_new, "matched": self.matched,
                "agreement_f1": 2 * self.matched / total if total else None,   # None: no detections
                "mean_box_iou": float(np.mean(self.box_ious)) if self.box_ious else None,
                "mean_mask_iou": float(np.mean(self.mask_ious)) if self.mask_ious else None}


def per_feed(pooled: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]], n: int
             ) -> list[dict[str, np.ndarray]] | None:
    """Pooled outputs (each flattened and concatenated over ``n`` equal-shaped feeds, as
    ``lsc.passes.forwards.pooled_outputs`` gives them) back to one dict per feed, with the
    outputs' static ``shapes``; None when a shape is unknown or does not fit."""
    out: list[dict[str, np.ndarray]] = [{} for _ in range(n)]
    for name, flat in pooled.items():
        shape = shapes.get(name)
        if not shape or any(not isinstance(d, int) or d <= 0 for d in shape) \
                or flat.size != n * int(np.prod(shape)):
            return None
        arr = flat.reshape((n,) + tuple(shape))
        for i in range(n):
            out[i][name] = arr[i]
    return out


def compare(refs: list[dict[str, np.ndarray]], news: list[dict[str, np.ndarray]],
            input_hw: tuple[int, int] | None) -> dict[str, Any]:
    """{"layout", "branches": {key: {cosine, rel_l2, r2}}, "task": detection agreement or a
    sentence} of candidate outputs ``news`` against ``refs`` (one dict per feed)."""
    if not refs:
        return {"layout": None, "branches": {}, "task": "no feeds"}
    layout = yolo_layout(refs[0], input_hw)
    br = Agreement()
    dets = None
    if layout is not None and input_hw is not None:
        first = refs[0]
        proto_hw = first[layout.proto].shape[2:] if layout.proto else None
        dets = DetectionAgreement(layout, input_hw, proto_hw, first[layout.output0].shape[2])
    for r, c in zip(refs, news):
        rb, cb = branches(r, layout), branches(c, layout)
        for k in rb:
            br.add(k, rb[k], cb[k])
        if dets is not None:
            dets.add(r, c)
    return {"layout": None if layout is None else layout.task, "branches": br.result(),
            "task": dets.result() if dets is not None else "no YOLO outputs: no task-level figure"}


def min_cosine(fid: dict[str, dict[str, float]]) -> tuple[str, float]:
    """The key and value of the smallest cosine in a per-key figure."""
    k = min(fid, key=lambda n: fid[n]["cosine"])
    return k, float(fid[k]["cosine"])
