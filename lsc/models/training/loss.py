"""YOLOv8 instance-segmentation loss on the raw head outputs (``outputs.RawOutputs``).

Design of ultralytics' ``v8SegmentationLoss`` (YOLOv8, Jocher et al. 2023), written anew:

- Decode: per anchor, per side, softmax over reg_max = 16 bins, expectation Σ k·p_k
  (grid units) → ltrb distances → xyxy box in grid units (``boxes.dist2bbox``).
- Assignment: ``TaskAlignedAssigner`` (topk 10, α 0.5, β 6) on detached sigmoid scores
  and boxes, in input pixels.
- Class: BCE-with-logits of all anchors' logits against the soft target scores, summed,
  divided by S = max(Σ target scores, 1).
- Box (positives only, weight w_a = Σ_c target_score_ac): Σ w_a (1 - CIoU(p_a, t_a)) / S.
- DFL: target ltrb distance d (grid units, clamped to [0, reg_max - 1.01]) between bins
  l = ⌊d⌋ and l + 1; loss = CE(logits, l)·(l + 1 - d) + CE(logits, l + 1)·(d - l), mean over
  the 4 sides, Σ w_a · / S.
- Mask (positives only): logits = coeffs_a · protos (ph × pw), BCE-with-logits against the
  assigned GT's mask at prototype resolution (soft area fractions allowed), cropped to the
  assigned GT box at prototype resolution, mean over the proto plane, divided by the box's
  normalized area (w·h / (W·H)) — i.e. the mean BCE inside the box; summed over positives
  and divided by the number of positives of the whole batch.
- Total = (7.5·box + 7.5·mask + 0.5·cls + 1.5·dfl) · B (ultralytics uses the box gain for
  the mask term too; the ×B makes the gradient scale independent of the batch size under
  mean-reduced terms). ``SegLoss.__call__`` returns (total, items (4,) detached: box, mask,
  cls, dfl).

Targets (``data.Batch``): ``cls`` (B, M) int, ``boxes`` (B, M, 4) xyxy input pixels,
``valid`` (B, M) bool, ``masks`` (B, M, ph, pw) float in [0, 1] at prototype resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from lsc.models.training.assigner import TaskAlignedAssigner
from lsc.models.training.boxes import anchor_grid, bbox2dist, bbox_ciou, dist2bbox
from lsc.models.training.outputs import RawOutputs


@dataclass(frozen=True)
class LossGains:
    box: float = 7.5
    mask: float = 7.5
    cls: float = 0.5
    dfl: float = 1.5


def crop_mask(masks: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Zero ``masks`` (n, h, w) outside ``boxes`` (n, 4) xyxy in mask pixels (pixel centres
    c + 0.5 are not used: a column x is inside when x1 <= x < x2, as ultralytics)."""
    _, h, w = masks.shape
    x1, y1, x2, y2 = boxes[:, :, None].unbind(1)
    cols = torch.arange(w, device=masks.device, dtype=boxes.dtype)[None, None, :]
    rows = torch.arange(h, device=masks.device, dtype=boxes.dtype)[None, :, None]
    inside = (cols >= x1[..., None]) & (cols < x2[..., None]) & (rows >= y1[..., None]) & (rows < y2[..., None])
    return masks * inside


def dfl_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Distribution focal loss: logits (n, 4, reg_max), target (n, 4) → (n,) mean over sides."""
    n, s, r = logits.shape
    tl = target.long()
    tr = tl + 1
    wl = tr.to(target.dtype) - target
    wr = 1 - wl
    flat = logits.reshape(-1, r)
    ce_l = F.cross_entropy(flat, tl.reshape(-1), reduction="none").view(n, s)
    ce_r = F.cross_entropy(flat, tr.reshape(-1), reduction="none").view(n, s)
    return (ce_l * wl + ce_r * wr).mean(-1)


class SegLoss:
    """``SegLoss(nc)(raw, batch) -> (total, items)`` (module docstring)."""

    def __init__(self, num_classes: int, reg_max: int = 16, gains: LossGains = LossGains(),
                 topk: int = 10, alpha: float = 0.5, beta: float = 6.0):
        self.nc, self.reg_max, self.gains = num_classes, reg_max, gains
        self.assigner = TaskAlignedAssigner(num_classes, topk=topk, alpha=alpha, beta=beta)
        self.bins = torch.arange(reg_max, dtype=torch.float32)

    def decode(self, anchors: torch.Tensor, distri: torch.Tensor) -> torch.Tensor:
        """(B, A, 4·reg_max) logits → (B, A, 4) xyxy boxes in grid units."""
        B, A, _ = distri.shape
        prob = distri.view(B, A, 4, self.reg_max).softmax(-1)
        return dist2bbox(prob @ self.bins.to(distri.dtype), anchors)

    def __call__(self, raw: RawOutputs, batch) -> tuple[torch.Tensor, torch.Tensor]:
        distri, logits, coeffs, protos = raw.distri, raw.scores, raw.coeffs, raw.protos
        B, A, _ = logits.shape
        anchors, stride = anchor_grid(raw.level_hw, raw.strides, distri.dtype)
        if anchors.shape[0] != A:
            raise ValueError(f"{A} anchors in the head outputs but {anchors.shape[0]} from level shapes")
        imgsz_hw = (raw.level_hw[0][0] * raw.strides[0], raw.level_hw[0][1] * raw.strides[0])
        pred_boxes = self.decode(anchors, distri)                                       # grid units
        gt_cls, gt_boxes, valid = batch.cls, batch.boxes.to(distri.dtype), batch.valid
        _, t_boxes, t_scores, fg, t_idx = self.assigner(
            logits.detach().sigmoid(), pred_boxes.detach() * stride, anchors * stride,
            gt_cls, gt_boxes, valid)
        s_sum = t_scores.sum().clamp_min(1.0)
        zero = distri.sum() * 0.0
        l_cls = F.binary_cross_entropy_with_logits(logits, t_scores.to(logits.dtype), reduction="sum") / s_sum
        l_box = l_dfl = l_mask = zero + protos.sum() * 0.0 + coeffs.sum() * 0.0
        if bool(fg.any()):
            weight = t_scores.sum(-1)[fg]                                                # (P,)
            t_grid = t_boxes / stride
            ciou = bbox_ciou(pred_boxes[fg], t_grid[fg])
            l_box = ((1.0 - ciou) * weight).sum() / s_sum
            t_ltrb = bbox2dist(anchors, t_grid, self.reg_max - 1)
            l_dfl = (dfl_loss(distri[fg].view(-1, 4, self.reg_max), t_ltrb[fg]) * weight).sum() / s_sum
            l_mask = self.mask_loss(fg, t_idx, t_boxes, coeffs, protos, batch.masks, imgsz_hw)
        g = self.gains
        items = torch.stack((l_box * g.box, l_mask * g.mask, l_cls * g.cls, l_dfl * g.dfl))
        return items.sum() * B, items.detach()

    @staticmethod
    def mask_loss(fg, t_idx, t_boxes, coeffs, protos, gt_masks, imgsz_hw) -> torch.Tensor:
        """Σ over positives of the box-area-normalized prototype BCE, / number of positives."""
        _, nm, ph, pw = protos.shape
        H, W = imgsz_hw
        scale = t_boxes.new_tensor([pw / W, ph / H, pw / W, ph / H])
        area = ((t_boxes[..., 2] - t_boxes[..., 0]) * (t_boxes[..., 3] - t_boxes[..., 1])) / (H * W)
        total = protos.sum() * 0.0
        for b in range(fg.shape[0]):
            f = fg[b]
            if not bool(f.any()):
                continue
            gt = gt_masks[b][t_idx[b][f]].to(protos.dtype)                              # (P, ph, pw)
            pred = (coeffs[b][f] @ protos[b].reshape(nm, -1)).view(-1, ph, pw)
            bce = F.binary_cross_entropy_with_logits(pred, gt, reduction="none")
            per = crop_mask(bce, t_boxes[b][f] * scale).mean((1, 2)) / area[b][f].clamp_min(1e-9)
            total = total + per.sum()
        return total / fg.sum().clamp_min(1)
