"""The straightforward YOLOv8-seg post-processing: the executable definition and the baseline.

Written the obvious way over whole arrays (it allocates freely): transpose, threshold,
``xywh -> xyxy``, NMS, then every mask at full prototype resolution, resized to the input
frame with one ``cv2.resize`` per mask, thresholded and cropped (``mode="native"``; or
cropped at proto resolution before the resize, ``mode="proto"``). ``YoloSegPostprocessor``
must produce the same detections; the benchmark times both on the same raw outputs.

``nms="cv2"`` uses ``cv2.dnn.NMSBoxesBatched`` (float64 rectangles ``x, y, w, h``, stable
score sort, greedy); ``nms="greedy"`` is a plain Python greedy loop in float32 with the
torchvision IoU formula.
"""

from __future__ import annotations

import cv2
import numpy as np

from lsc.tasks.yoloseg.detections import Detections


def greedy_nms_loop(boxes_xyxy: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_thres: float) -> np.ndarray:
    """Textbook greedy class-aware NMS, one box at a time; indices best first (stable ties)."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float32)
    order = np.argsort(-np.asarray(scores, dtype=np.float32), kind="stable")
    thr = np.float32(iou_thres)
    kept: list[int] = []
    for j in order:
        bj = boxes[j]
        area_j = (bj[2] - bj[0]) * (bj[3] - bj[1])
        ok = True
        for i in kept:
            if classes[i] != classes[j]:
                continue
            bi = boxes[i]
            w = max(np.float32(0), min(bi[2], bj[2]) - max(bi[0], bj[0]))
            h = max(np.float32(0), min(bi[3], bj[3]) - max(bi[1], bj[1]))
            inter = w * h
            area_i = (bi[2] - bi[0]) * (bi[3] - bi[1])
            with np.errstate(divide="ignore", invalid="ignore"):
                iou = inter / (area_i + area_j - inter)
            if iou > thr:
                ok = False
                break
        if ok:
            kept.append(int(j))
    return np.asarray(kept, dtype=np.int64)


def cv2_nms(boxes_xyxy: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_thres: float) -> np.ndarray:
    """``cv2.dnn.NMSBoxesBatched`` on xyxy boxes (converted to x, y, w, h); indices best first."""
    if len(scores) == 0:
        return np.zeros(0, dtype=np.int64)
    b = np.asarray(boxes_xyxy, dtype=np.float64)
    xywh = np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], axis=1)
    idx = cv2.dnn.NMSBoxesBatched(xywh, np.ascontiguousarray(scores, dtype=np.float32),
                                  np.ascontiguousarray(classes, dtype=np.int32), -1.0, float(iou_thres))
    return np.asarray(idx, dtype=np.int64).reshape(-1)


def sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return np.float32(1.0) / (np.float32(1.0) + np.exp(-x))


def reference_masks(protos: np.ndarray, coeffs: np.ndarray, boxes_xyxy: np.ndarray, input_hw, return_prob: bool = False,
                    mode: str = "native"):
    """Masks (n, H, W) bool. ``native``: coeffs @ protos resized to the input, > 0, crop to the
    box at input resolution (``return_prob`` gives the resized logits). ``proto``: sigmoid,
    crop at proto resolution, resize each, > 0.5 (``return_prob`` gives the probabilities)."""
    nm, ph, pw = protos.shape
    H, W = input_hw
    n = coeffs.shape[0]
    if mode == "native":
        logit = (coeffs @ protos.reshape(nm, -1)).reshape(n, ph, pw)
        up = (np.stack([cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR) for p in logit]) if n
              else np.zeros((0, H, W), np.float32))
        b = np.asarray(boxes_xyxy, dtype=np.float32)
        c = np.arange(W, dtype=np.float32)[None, None, :]
        r = np.arange(H, dtype=np.float32)[None, :, None]
        inside = ((c >= b[:, 0, None, None]) & (c < b[:, 2, None, None])
                  & (r >= b[:, 1, None, None]) & (r < b[:, 3, None, None]))
        masks = (up > 0) & inside
        return (masks, up) if return_prob else masks
    prob = sigmoid((coeffs @ protos.reshape(nm, -1)).reshape(n, ph, pw))
    b = np.asarray(boxes_xyxy, dtype=np.float32)
    rx, ry = np.float32(pw / W), np.float32(ph / H)
    x1, x2 = (b[:, 0] * rx)[:, None, None], (b[:, 2] * rx)[:, None, None]
    y1, y2 = (b[:, 1] * ry)[:, None, None], (b[:, 3] * ry)[:, None, None]
    c = np.arange(pw, dtype=np.float32)[None, None, :]
    r = np.arange(ph, dtype=np.float32)[None, :, None]
    prob = prob * ((c >= x1) & (c < x2) & (r >= y1) & (r < y2))
    up = np.stack([cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR) for p in prob]) if n else np.zeros((0, H, W), np.float32)
    masks = up > 0.5
    return (masks, up) if return_prob else masks


def reference_postprocess(output0, output1, input_hw, num_classes: int, conf_thres=0.25, iou_thres=0.7,
                          max_det=100, max_candidates=30000, nms: str = "cv2", mask_mode: str = "native") -> Detections:
    """The whole pipeline the straightforward way (see the module docstring)."""
    pred = np.asarray(output0, dtype=np.float32)[0].T  # (A, C)
    protos = np.asarray(output1, dtype=np.float32)[0]
    nc = num_classes
    cls_scores = pred[:, 4 : 4 + nc]
    conf = cls_scores.max(axis=1)
    cand = np.flatnonzero(conf > np.float32(conf_thres))
    cand = cand[np.argsort(-conf[cand], kind="stable")][:max_candidates]
    p = pred[cand]
    half_w, half_h = p[:, 2] * np.float32(0.5), p[:, 3] * np.float32(0.5)
    boxes = np.stack([p[:, 0] - half_w, p[:, 1] - half_h, p[:, 0] + half_w, p[:, 1] + half_h], axis=1)
    scores = conf[cand]
    classes = cls_scores[cand].argmax(axis=1).astype(np.int64)
    if nms == "cv2":
        keep = cv2_nms(boxes, scores, classes, iou_thres)
    else:
        keep = greedy_nms_loop(boxes, scores, classes, iou_thres)
    keep = keep[:max_det]
    coeffs = np.ascontiguousarray(p[keep, 4 + nc :])
    masks = reference_masks(protos, coeffs, boxes[keep], input_hw, mode=mask_mode)
    return Detections(boxes[keep], scores[keep], classes[keep], masks)
