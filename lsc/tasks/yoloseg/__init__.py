"""Deterministic YOLOv8-seg post-processing and instance-mask metrics.

- ``YoloSegPostprocessor``: raw ``output0``/``output1`` -> ``Detections`` (decode, exact
  class-aware greedy NMS, masks), allocation-free after warm-up.
- ``evaluate_masks``: COCO-style mask mAP50-95, mAP50 and mean matched IoU;
  ``coco_eval_masks`` gives the same numbers through pycocotools / faster-coco-eval.
- ``reference``: the straightforward pipeline (definition and benchmark baseline).
"""

from lsc.tasks.yoloseg.detections import Detections
from lsc.tasks.yoloseg.metrics import MaskMetrics, coco_eval_masks, evaluate_masks, mask_iou
from lsc.tasks.yoloseg.nms import GreedyNMS, nms_indices
from lsc.tasks.yoloseg.postprocess import YoloSegPostprocessor, anchor_count

__all__ = [
    "Detections",
    "GreedyNMS",
    "MaskMetrics",
    "YoloSegPostprocessor",
    "anchor_count",
    "coco_eval_masks",
    "evaluate_masks",
    "mask_iou",
    "nms_indices",
]
