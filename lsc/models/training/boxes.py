"""Box geometry shared by the assigner and the loss (xyxy boxes, anchor points).

- ``bbox_ciou(a, b)``: Complete-IoU (Zheng et al. 2020) of matching rows,
  CIoU = IoU - ρ²/c² - α·v with ρ the centre distance, c the diagonal of the smallest
  enclosing box, v = 4/π²·(atan(w_b/h_b) - atan(w_a/h_a))² and α = v / (v - IoU + 1 + eps)
  (α is treated as a constant in the backward pass, as in ultralytics).
- ``anchor_grid``: anchor centres (A, 2) in grid units and strides (A, 1) per level,
  offset 0.5, row-major per level, levels in stride order (the order of ``output0``).
- ``dist2bbox`` / ``bbox2dist``: (l, t, r, b) distances from an anchor ↔ xyxy.
"""

from __future__ import annotations

import math

import torch

EPS = 1e-7


def bbox_ciou(a: torch.Tensor, b: torch.Tensor, eps: float = EPS) -> torch.Tensor:
    """CIoU of boxes ``a`` and ``b`` (..., 4) xyxy, broadcast; returns (...,)."""
    ax1, ay1, ax2, ay2 = a.unbind(-1)
    bx1, by1, bx2, by2 = b.unbind(-1)
    w1, h1 = ax2 - ax1, ay2 - ay1 + eps
    w2, h2 = bx2 - bx1, by2 - by1 + eps
    inter = (torch.minimum(ax2, bx2) - torch.maximum(ax1, bx1)).clamp_min(0) * \
            (torch.minimum(ay2, by2) - torch.maximum(ay1, by1)).clamp_min(0)
    union = w1 * h1 + w2 * h2 - inter + eps
    iou = inter / union
    cw = torch.maximum(ax2, bx2) - torch.minimum(ax1, bx1)
    ch = torch.maximum(ay2, by2) - torch.minimum(ay1, by1)
    c2 = cw.pow(2) + ch.pow(2) + eps
    rho2 = ((bx1 + bx2 - ax1 - ax2).pow(2) + (by1 + by2 - ay1 - ay2).pow(2)) / 4
    v = (4 / math.pi ** 2) * (torch.atan(w2 / h2) - torch.atan(w1 / h1)).pow(2)
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


def anchor_grid(level_hw, strides, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor centres (A, 2) = (x, y) in grid units and their strides (A, 1)."""
    points, stride_list = [], []
    for (h, w), s in zip(level_hw, strides):
        sy, sx = torch.meshgrid(torch.arange(h, dtype=dtype) + 0.5, torch.arange(w, dtype=dtype) + 0.5,
                                indexing="ij")
        points.append(torch.stack((sx, sy), -1).view(-1, 2))
        stride_list.append(torch.full((h * w, 1), float(s), dtype=dtype))
    return torch.cat(points), torch.cat(stride_list)


def dist2bbox(distance: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """(..., 4) ltrb distances from ``anchors`` (..., 2) → xyxy."""
    lt, rb = distance.split((2, 2), -1)
    return torch.cat((anchors - lt, anchors + rb), -1)


def bbox2dist(anchors: torch.Tensor, boxes: torch.Tensor, max_dist: float) -> torch.Tensor:
    """xyxy ``boxes`` → ltrb distances from ``anchors``, clamped to [0, max_dist - 0.01]."""
    x1y1, x2y2 = boxes.split((2, 2), -1)
    return torch.cat((anchors - x1y1, x2y2 - anchors), -1).clamp(0, max_dist - 0.01)
