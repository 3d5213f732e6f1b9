"""YOLOv8-seg post-processing: decode, exact class-aware NMS, mask reconstruction.

Raw outputs (ultralytics YOLOv8-seg export, batch 1):

- ``output0`` (1, 4 + nc + nm, A): rows 0-3 box ``cx, cy, w, h`` in input pixels, rows
  4 .. 4+nc class probabilities (already sigmoid'ed), then nm mask coefficients;
  A = sum over strides 8, 16, 32 of (H/s)(W/s).
- ``output1`` (1, nm, ph, pw): mask prototypes (ph = H/4, pw = W/4 for YOLOv8).

Pipeline (ultralytics ``non_max_suppression`` + ``process_mask``, single label per anchor):

1. conf_a = max_c score[c, a]; candidates are anchors with conf_a > conf_thres.
2. Rank candidates by conf descending, ties by anchor index ascending, and keep the best
   ``max_candidates`` (ultralytics' ``max_nms``). The rank is one int64 key per anchor,
   ``-(bits(conf) << 32) + a`` (bits of a non-negative float32 order like the float), with
   non-candidates forced to key ``a >= 0`` behind every candidate; keys are unique, so an
   in-place ``partition`` + ``sort`` gives exactly the stable order without allocating.
3. Boxes ``x1 = cx - w/2 ...``; class = first argmax over the class scores.
4. Exact greedy class-aware NMS (``nms.GreedyNMS``), at most ``max_det`` kept, best first.
5. Masks (``masks.MaskAssembler``), ``mask_mode="native"`` (default): coefficients .
   prototypes, bilinear upsampling of the logits to the input size, > 0, cropped to the box
   at input resolution (ultralytics' ``process_mask_native``); ``mask_mode="proto"``:
   sigmoid, cropped at proto resolution, upsampled, > 0.5 (``process_mask``). Cropping at
   proto resolution costs small instances most of their mask: masks.py has the figures.

Determinism: no randomness, unique sort keys, fixed loop order. Memory: every buffer is
sized at construction from A, ``max_candidates`` and ``max_det``; a frame with float32,
C-contiguous inputs of the declared shapes allocates no array memory after the first call
(only a few transient Python view objects). Other dtypes are converted, which allocates.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from lsc.errors import LscInputError
from lsc.tasks.yoloseg.detections import Detections
from lsc.tasks.yoloseg.masks import MaskAssembler
from lsc.tasks.yoloseg.nms import GreedyNMS

STRIDES = (8, 16, 32)
MAX_NMS = 30000  # ultralytics' cap on boxes entering NMS


def anchor_count(input_hw: tuple[int, int], strides=STRIDES) -> int:
    """A = sum over strides of ceil(H/s) * ceil(W/s) (exact division for YOLO input sizes)."""
    H, W = input_hw
    return int(sum(-(-H // s) * -(-W // s) for s in strides))


def _gather_rows(pred: np.ndarray, first: int, count: int, cols: np.ndarray, out: np.ndarray) -> None:
    """out[r] = pred[first + r, cols] for r < count, one contiguous 1-D take per row.

    (``np.take(..., axis=1)`` copies element by element and a broadcast index build makes
    numpy allocate iterator buffers; row takes do neither.)
    """
    for r in range(count):
        np.take(pred[first + r], cols, out=out[r], mode="clip")


def _no_stage(j: int) -> None:
    """The default stage hook of ``YoloSegPostprocessor.__call__``: nothing."""


class YoloSegPostprocessor:
    """Deterministic, allocation-free-after-warm-up YOLOv8-seg post-processing for batch 1.

    ``input_hw`` (H, W) of the network input; ``proto_hw`` defaults to (H/4, W/4);
    ``max_candidates`` caps the boxes entering NMS (default min(A, 30000), ultralytics'
    ``max_nms``); ``num_anchors`` overrides A for non-standard heads; NMS uses its matrix
    strategy up to ``nms_matrix_limit`` candidates (``nms.GreedyNMS``). Memory held:
    ``max_det * H * W`` bytes of masks plus O(A + max_candidates * nc) and O(nms_matrix_limit**2) scratch.
    """

    #: the stages of ``__call__`` in order; its ``at(j)`` hook runs before stage j
    STAGES = ("rank", "decode", "nms", "gather", "masks")

    @classmethod
    def for_outputs(cls, output0_shape, output1_shape, input_hw: tuple[int, int],
                    **kw) -> "YoloSegPostprocessor":
        """The post-processor sized for a head's raw output shapes, ``output0`` (1, 4+nc+nm, A)
        and ``output1`` (1, nm, ph, pw): class and mask counts, proto size and anchors read from
        them (``kw``: the other arguments). LscInputError when they are not a YOLOv8-seg head."""
        s0, s1 = tuple(output0_shape), tuple(output1_shape)
        if len(s0) != 3 or len(s1) != 4:
            raise LscInputError(f"not a YOLOv8-seg head: outputs {s0} and {s1}")
        nm = int(s1[1])
        nc = int(s0[1]) - 4 - nm
        if nc < 1:
            raise LscInputError(f"not a YOLOv8-seg head: {s0[1]} channels for {nm} masks")
        return cls(tuple(input_hw), nc, nm, proto_hw=tuple(int(v) for v in s1[2:]),
                   num_anchors=int(s0[2]), **kw)

    def __init__(
        self,
        input_hw: tuple[int, int],
        num_classes: int,
        num_masks: int = 32,
        proto_hw: tuple[int, int] | None = None,
        max_det: int = 100,
        conf_thres: float = 0.25,
        iou_thres: float = 0.7,
        max_candidates: int | None = None,
        num_anchors: int | None = None,
        nms_matrix_limit: int = 512,
        mask_mode: str = "native",
    ) -> None:
        H, W = (int(v) for v in input_hw)
        if H < 1 or W < 1:
            raise LscInputError(f"input_hw must be positive, got {input_hw}")
        if num_classes < 1 or num_masks < 1:
            raise LscInputError(f"num_classes and num_masks must be >= 1, got {num_classes}, {num_masks}")
        if not 0.0 <= conf_thres < 1.0:
            raise LscInputError(f"conf_thres must be in [0, 1), got {conf_thres}")
        self.input_hw = (H, W)
        self.proto_hw = (H // 4, W // 4) if proto_hw is None else tuple(int(v) for v in proto_hw)
        self.num_classes = int(num_classes)
        self.num_masks = int(num_masks)
        self.max_det = int(max_det)
        self.conf_thres = np.float32(conf_thres)
        self.num_anchors = anchor_count((H, W)) if num_anchors is None else int(num_anchors)
        A = self.num_anchors
        if A >= 2**31:
            raise LscInputError(f"{A} anchors do not fit the 32-bit rank key")
        self.max_candidates = min(A, MAX_NMS) if max_candidates is None else int(max_candidates)
        if self.max_candidates < 1:
            raise LscInputError(f"max_candidates must be >= 1, got {max_candidates}")
        self.channels = 4 + self.num_classes + self.num_masks
        M, nc, nm, D = self.max_candidates, self.num_classes, self.num_masks, self.max_det

        self._nms = GreedyNMS(M, D, iou_thres, matrix_limit=nms_matrix_limit)
        self._masks = MaskAssembler((H, W), self.proto_hw, nm, D, mode=mask_mode)
        # per anchor
        self._conf = np.zeros(A, dtype=np.float32)
        self._conf_bits = self._conf.view(np.int32)
        self._is_cand = np.zeros(A, dtype=bool)
        self._not_cand = np.zeros(A, dtype=bool)
        self._key = np.zeros(A, dtype=np.int64)
        self._anchor_ids = np.arange(A, dtype=np.int64)
        # per candidate
        self._order = np.zeros(M, dtype=np.int64)
        self._g4 = np.zeros(4 * M, dtype=np.float32)
        self._gcls = np.zeros(nc * M, dtype=np.float32)
        self._gclsT = np.zeros(M * nc, dtype=np.float32)
        self._cand = np.zeros((7, M), dtype=np.float32)  # x1 y1 x2 y2 area score half-extent
        self._cand_cls = np.zeros(M, dtype=np.int64)
        # per detection
        self._cols = np.zeros((4, D), dtype=np.float32)
        self._boxes = np.zeros((D, 4), dtype=np.float32)
        self._scores = np.zeros(D, dtype=np.float32)
        self._classes = np.zeros(D, dtype=np.int64)
        self._anchors = np.zeros(D, dtype=np.int64)
        self._gcoef = np.zeros(nm * D, dtype=np.float32)
        self._coef = np.zeros((D, nm), dtype=np.float32)
        self._half = np.float32(0.5)

    @property
    def mask_mode(self) -> str:
        """"native" or "proto" (``masks.MaskAssembler``)."""
        return self._masks.mode

    # -- input checks ---------------------------------------------------------------
    def _check(self, output0, output1) -> tuple[np.ndarray, np.ndarray]:
        o0 = output0 if isinstance(output0, np.ndarray) else np.asarray(output0)
        o1 = output1 if isinstance(output1, np.ndarray) else np.asarray(output1)
        want0 = (1, self.channels, self.num_anchors)
        want1 = (1, self.num_masks) + self.proto_hw
        if o0.shape != want0:
            raise LscInputError(f"output0 has shape {o0.shape}, expected {want0} (1, 4+nc+nm, anchors)")
        if o1.shape != want1:
            raise LscInputError(f"output1 has shape {o1.shape}, expected {want1} (1, nm, ph, pw)")
        if o0.dtype != np.float32 or not o0.flags.c_contiguous:
            o0 = np.ascontiguousarray(o0, dtype=np.float32)
        if o1.dtype != np.float32 or not o1.flags.c_contiguous:
            o1 = np.ascontiguousarray(o1, dtype=np.float32)
        return o0[0], o1[0]

    def _empty(self) -> Detections:
        return Detections(self._boxes[:0], self._scores[:0], self._classes[:0], self._masks.masks[:0])

    # -- the pipeline ---------------------------------------------------------------
    def _rank(self, scores: np.ndarray) -> int:
        """Fill ``_order[:m]`` with the best m candidate anchors (stable order); returns m."""
        conf, key = self._conf, self._key
        np.max(scores, axis=0, out=conf)
        np.greater(conf, self.conf_thres, out=self._is_cand)
        m = min(int(np.count_nonzero(self._is_cand)), self.max_candidates)
        if m == 0:
            return 0
        np.logical_not(self._is_cand, out=self._not_cand)
        np.copyto(key, self._conf_bits)
        np.copyto(key, 0, where=self._not_cand)
        np.left_shift(key, 32, out=key)
        np.negative(key, out=key)
        np.add(key, self._anchor_ids, out=key)
        if m < key.shape[0]:
            key.partition(m - 1)
        head = key[:m]
        head.sort()
        np.bitwise_and(head, 0xFFFFFFFF, out=self._order[:m])
        return m

    def _decode(self, pred: np.ndarray, m: int) -> None:
        """Candidate boxes (xyxy), areas, scores and classes into ``_cand*``."""
        nc = self.num_classes
        order = self._order[:m]
        g4 = self._g4[: 4 * m].reshape(4, m)
        np.take(pred[:4], order, axis=1, out=g4, mode="clip")
        cand = self._cand[:, :m]
        x1, y1, x2, y2, area, score, half = cand
        np.multiply(g4[2], self._half, out=half)
        np.subtract(g4[0], half, out=x1)
        np.add(g4[0], half, out=x2)
        np.multiply(g4[3], self._half, out=half)
        np.subtract(g4[1], half, out=y1)
        np.add(g4[1], half, out=y2)
        np.subtract(x2, x1, out=half)
        np.subtract(y2, y1, out=area)
        np.multiply(half, area, out=area)
        np.take(self._conf, order, out=score, mode="clip")
        cls = self._cand_cls[:m]
        if nc == 1:
            cls.fill(0)
        else:
            g = self._gcls[: nc * m].reshape(nc, m)
            _gather_rows(pred, 4, nc, order, g)
            gT = self._gclsT[: m * nc].reshape(m, nc)
            np.copyto(gT, g.T)
            np.argmax(gT, axis=1, out=cls)

    def __call__(self, output0, output1, at: Callable[[int], None] | None = None) -> Detections:
        """Detections for one frame: views into this object's buffers (see ``Detections.copy``).

        ``at(j)``, where given, is called before stage j of ``STAGES`` (fault injection flips a
        live buffer there); it is the same computation with or without it."""
        at = at or _no_stage
        pred, protos = self._check(output0, output1)
        nc, nm = self.num_classes, self.num_masks
        at(0)
        m = self._rank(pred[4 : 4 + nc])
        if m == 0:
            return self._empty()
        at(1)
        self._decode(pred, m)
        x1, y1, x2, y2, area, score, _ = self._cand[:, :m]
        at(2)
        with np.errstate(divide="ignore", invalid="ignore"):
            k = self._nms.run(x1, y1, x2, y2, area, self._cand_cls, m)
        at(3)
        keep = self._nms.keep[:k]
        cols = self._cols
        for c in range(4):
            np.take(self._cand[c, :m], keep, out=cols[c, :k], mode="clip")
        boxes = self._boxes[:k]
        np.copyto(boxes, cols[:, :k].T)
        scores = self._scores[:k]
        np.take(score, keep, out=scores, mode="clip")
        classes = self._classes[:k]
        np.take(self._cand_cls[:m], keep, out=classes, mode="clip")
        anchors = self._anchors[:k]
        np.take(self._order[:m], keep, out=anchors, mode="clip")
        gcoef = self._gcoef[: nm * k].reshape(nm, k)
        _gather_rows(pred, 4 + nc, nm, anchors, gcoef)
        coef = self._coef[:k]
        np.copyto(coef, gcoef.T)
        at(4)
        masks = self._masks.run(protos, coef, boxes, k)
        return Detections(boxes, scores, classes, masks)
