"""Outcomes of one injection against the golden run of the same frame (docs/faults.md).

- masked: the raw outputs are bit-identical (or the machine state re-joined the golden one);
- tolerable SDC: raw outputs differ, the post-processed detections are equivalent: every
  golden detection matches one faulty detection at box IoU ≥ ``box_iou`` (greedy by golden
  score), none is left over on either side, every match keeps its class and its mask IoU
  with the golden mask is at least 1 − ``mask_tol``;
- critical SDC: anything else on the detections (false negative, false positive, class
  change, mask IoU drop beyond the tolerance); for a model without a YOLOv8-seg head, any
  output difference;
- DUE: a detected error (trap, illegal instruction, validator rejection: ``Detected``) or a
  run longer than ``due_cycles`` × the golden frame's cycles.

Detections are those of ``lsc.tasks.yoloseg.YoloSegPostprocessor`` at ``conf`` (default
the display threshold of ``lsc eval``) with ``lsc eval``'s NMS IoU and detection cap. Non-finite
values (a host float upset can make NaN or Inf) are judged through the detections: a faulty
detection whose score is not ≥ ``conf`` (NaN included) is not a detection, a non-finite box
matches nothing; a NaN the post-processing drops (a non-candidate anchor) changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Mapping

import numpy as np

from lsc.compiler.evaluate import IOU_THRES, MAX_DET, VIS_CONF
from lsc.errors import LscInputError
from lsc.inject.stats import check_fraction


class Outcome(str, Enum):
    MASKED = "masked"
    TOLERABLE = "tolerable_sdc"
    CRITICAL = "critical_sdc"
    DUE = "due"


OUTCOMES = tuple(Outcome)


@dataclass(frozen=True)
class Thresholds:
    """What separates the outcomes (flags of ``lsc inject run``)."""

    box_iou: float = 0.5          # a detection matches at box IoU >= this
    mask_tol: float = 0.1         # tolerated drop of mask IoU against the golden mask
    conf: float = VIS_CONF        # detections kept by the post-processing
    due_cycles: float = 2.0       # a run longer than this many golden frames is a DUE

    def checked(self) -> "Thresholds":
        check_fraction(self.box_iou, "--box-iou")
        check_fraction(self.mask_tol, "--mask-tol")
        check_fraction(self.conf, "--conf")
        if not self.due_cycles > 1.0 or self.due_cycles != self.due_cycles:
            raise LscInputError(f"--due-cycles must be above 1, got {self.due_cycles!r}")
        return self


def _box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) IoU of xyxy boxes."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    a, b = a.astype(np.float64), b.astype(np.float64)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=1)  # noqa: E731
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


class Judge:
    """Post-processes outputs and compares detections (one per frame size and head)."""

    def __init__(self, outputs: Mapping[str, np.ndarray], input_hw: tuple[int, int], th: Thresholds):
        self.th = th
        self.post = None
        arrays = list(outputs.values())
        if len(arrays) == 2:            # a YOLOv8-seg head is judged on its detections
            from lsc.tasks.yoloseg import YoloSegPostprocessor

            try:
                self.post = YoloSegPostprocessor.for_outputs(
                    arrays[0].shape, arrays[1].shape, input_hw, max_det=MAX_DET,
                    conf_thres=th.conf, iou_thres=IOU_THRES)
            except LscInputError:       # another model: compared on its raw outputs
                self.post = None

    def detections(self, outputs: Mapping[str, np.ndarray]):
        if self.post is None:
            return None
        o0, o1 = outputs.values()
        return self.post(o0, o1).copy()

    def sdc(self, golden, outputs: Mapping[str, np.ndarray]) -> tuple[Outcome, str]:
        """(tolerable or critical, why) for outputs that differ from the golden ones."""
        if self.post is None:
            return Outcome.CRITICAL, "outputs differ (no detection head to judge)"
        with np.errstate(all="ignore"):
            return self.compare(golden, self.detections(outputs))

    def compare(self, g, f) -> tuple[Outcome, str]:
        with np.errstate(invalid="ignore"):
            keep = np.asarray(f.scores >= self.th.conf)
        if not keep.all():                       # a corrupted score below the threshold
            f = type(f)(f.boxes[keep], f.scores[keep], f.classes[keep], f.masks[keep])
        with np.errstate(all="ignore"):
            ious = _box_iou(g.boxes, f.boxes)
        used = np.zeros(len(f), bool)
        for i in np.argsort(-g.scores, kind="stable"):
            cand = np.where(~used & (ious[i] >= self.th.box_iou), ious[i], -1.0)
            j = int(np.argmax(cand)) if len(f) else -1
            if j < 0 or cand[j] < 0:
                return Outcome.CRITICAL, "false negative"
            used[j] = True
            if g.classes[i] != f.classes[j]:
                return Outcome.CRITICAL, "class change"
            if self._mask_iou(g.masks[i], f.masks[j]) < 1.0 - self.th.mask_tol:
                return Outcome.CRITICAL, "mask IoU drop"
        if not used.all():
            return Outcome.CRITICAL, "false positive"
        return Outcome.TOLERABLE, "detections equivalent"

    @staticmethod
    def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
        union = np.count_nonzero(a | b)
        return 1.0 if union == 0 else np.count_nonzero(a & b) / union
