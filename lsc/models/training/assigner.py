"""Task-aligned label assignment (TOOD, Feng et al. 2021; YOLOv8's ``TaskAlignedAssigner``).

Inputs per image b: predicted class probabilities s (A, C), predicted boxes p (A, 4) and
anchor centres (A, 2), all in input pixels; M ground-truth boxes g (M, 4) xyxy with
labels and a validity mask (padding rows are invalid).

1. Candidates: anchor a is a candidate of GT j when its centre lies strictly inside g_j
   (every ltrb distance > 1e-9).
2. Alignment metric of a candidate: t_ja = s_a[label_j]^α · CIoU(g_j, p_a).clamp(0)^β
   (α = 0.5, β = 6); 0 for non-candidates.
3. Per GT, the ``topk`` (10) anchors of largest t_ja are kept (ties by torch.topk); an
   anchor listed more than once because the metric was 0 everywhere is dropped.
   positives = top-k ∩ candidates ∩ valid GT.
4. An anchor positive for several GTs keeps only the GT of highest CIoU with its box.
5. Targets of a positive anchor a with GT j: label_j, box g_j and soft score
   t_ja · max_a'(CIoU_ja') / (max_a' t_ja' + eps) on the label's channel (0 elsewhere);
   negatives get all-zero scores.

Returns (target_labels (B, A), target_bboxes (B, A, 4), target_scores (B, A, C),
fg_mask (B, A) bool, target_gt_idx (B, A)).
"""

from __future__ import annotations

import torch

from lsc.models.training.boxes import bbox_ciou


class TaskAlignedAssigner:
    def __init__(self, num_classes: int, topk: int = 10, alpha: float = 0.5, beta: float = 6.0,
                 eps: float = 1e-9):
        self.num_classes, self.topk, self.alpha, self.beta, self.eps = num_classes, topk, alpha, beta, eps

    @torch.no_grad()
    def __call__(self, pd_scores: torch.Tensor, pd_bboxes: torch.Tensor, anc_points: torch.Tensor,
                 gt_labels: torch.Tensor, gt_bboxes: torch.Tensor, mask_gt: torch.Tensor):
        """pd_scores (B, A, C) probabilities; pd_bboxes (B, A, 4) xyxy; anc_points (A, 2);
        gt_labels (B, M) int; gt_bboxes (B, M, 4) xyxy; mask_gt (B, M) bool."""
        B, A, C = pd_scores.shape
        M = gt_bboxes.shape[1]
        device = pd_scores.device
        if M == 0:
            return (torch.zeros(B, A, dtype=torch.long, device=device), torch.zeros_like(pd_bboxes),
                    torch.zeros_like(pd_scores), torch.zeros(B, A, dtype=torch.bool, device=device),
                    torch.zeros(B, A, dtype=torch.long, device=device))
        mask_gt = mask_gt.bool()
        labels = gt_labels.long().clamp(0, C - 1)
        in_gts = self.candidates(anc_points, gt_bboxes) & mask_gt[..., None]          # (B, M, A)
        metric, overlaps = self.metrics(pd_scores, pd_bboxes, labels, gt_bboxes, in_gts)
        topk = self.select_topk(metric, mask_gt)                                          # (B, M, A)
        mask_pos = topk & in_gts
        target_gt_idx, fg_mask, mask_pos = self.highest_overlaps(mask_pos, overlaps)
        batch = torch.arange(B, device=device)[:, None]
        target_labels = labels[batch, target_gt_idx]                                      # (B, A)
        target_bboxes = gt_bboxes[batch, target_gt_idx]                                   # (B, A, 4)
        target_scores = torch.nn.functional.one_hot(target_labels, C).to(pd_scores.dtype)
        target_scores = target_scores * fg_mask[..., None]
        metric = metric * mask_pos
        pos_metric = metric.amax(-1, keepdim=True)                                        # (B, M, 1)
        pos_overlaps = (overlaps * mask_pos).amax(-1, keepdim=True)
        norm = (metric * pos_overlaps / (pos_metric + self.eps)).amax(-2)                 # (B, A)
        return target_labels, target_bboxes, target_scores * norm[..., None], fg_mask, target_gt_idx

    def candidates(self, anc_points: torch.Tensor, gt_bboxes: torch.Tensor) -> torch.Tensor:
        """(B, M, A) bool: anchor centre strictly inside the GT box."""
        lt, rb = gt_bboxes[..., None, :2], gt_bboxes[..., None, 2:]                      # (B, M, 1, 2)
        deltas = torch.cat((anc_points[None, None] - lt, rb - anc_points[None, None]), -1)
        return deltas.amin(-1) > self.eps

    def metrics(self, pd_scores, pd_bboxes, labels, gt_bboxes, in_gts):
        """Alignment metric and CIoU overlaps (B, M, A), zero outside candidates."""
        B, A, _ = pd_scores.shape
        M = gt_bboxes.shape[1]
        overlaps = torch.zeros(B, M, A, dtype=pd_bboxes.dtype, device=pd_bboxes.device)
        scores = torch.zeros_like(overlaps)
        b, m, a = in_gts.nonzero(as_tuple=True)
        scores[b, m, a] = pd_scores[b, a, labels[b, m]]
        overlaps[b, m, a] = bbox_ciou(gt_bboxes[b, m], pd_bboxes[b, a]).clamp_min(0).to(overlaps.dtype)
        metric = scores.pow(self.alpha) * overlaps.pow(self.beta)
        return metric, overlaps

    def select_topk(self, metric: torch.Tensor, mask_gt: torch.Tensor) -> torch.Tensor:
        """(B, M, A) bool: each valid GT's top-k anchors by metric, de-duplicated."""
        k = min(self.topk, metric.shape[-1])
        idx = metric.topk(k, dim=-1, largest=True).indices                               # (B, M, k)
        idx = idx.masked_fill(~mask_gt[..., None], 0)
        count = torch.zeros_like(metric, dtype=torch.int8)
        count.scatter_add_(-1, idx, torch.ones_like(idx, dtype=torch.int8))
        count = count * mask_gt[..., None]
        return count == 1

    @staticmethod
    def highest_overlaps(mask_pos: torch.Tensor, overlaps: torch.Tensor):
        """Resolve anchors positive for several GTs to the GT of highest overlap."""
        M = mask_pos.shape[1]
        fg = mask_pos.sum(-2)                                                             # (B, A)
        if fg.max() > 1:
            multi = (fg[:, None] > 1).expand(-1, M, -1)
            best = torch.nn.functional.one_hot(overlaps.argmax(1), M).permute(0, 2, 1).bool()
            mask_pos = torch.where(multi, best, mask_pos)
            fg = mask_pos.sum(-2)
        return mask_pos.float().argmax(-2), fg > 0, mask_pos
