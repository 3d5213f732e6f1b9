"""Exact greedy class-aware non-maximum suppression on preallocated buffers.

Preconditions: the ``n`` candidates are already sorted best first (the caller decides the
tie-break; the post-processor uses score descending, anchor index ascending). Boxes are
``x1, y1, x2, y2`` float32 with ``x2 >= x1`` and ``y2 >= y1``; ``area = (x2-x1)*(y2-y1)``.

Math (torchvision ``nms`` / ``batched_nms``, evaluated in float32): walking the candidates in
order, candidate ``j`` is kept iff no already-kept candidate ``i`` of the same class has

    IoU(i, j) = inter / (area_i + area_j - inter) > iou_thres,
    inter = max(0, min(x2_i, x2_j) - max(x1_i, x1_j)) * max(0, min(y2_i, y2_j) - max(y1_i, y1_j)).

A 0/0 IoU (two empty boxes) is NaN, which is not ``> iou_thres``: both are kept, as in
torchvision. Classes are compared for equality instead of offsetting coordinates by class
(the usual ``batched_nms`` trick), so no precision is lost on large class offsets.

Vectorization, two exact strategies with the same float32 arithmetic:

- matrix (n <= ``matrix_limit``): the whole n x n "i suppresses j" table (IoU > thr and same
  class) in ~30 numpy calls on contiguous n*n scratch (operands are broadcast by
  ``np.copyto``, which, unlike a broadcasting ufunc, needs no iterator buffers); then the
  greedy walk costs two calls per kept box: OR its row into the removed set, find the
  first candidate not removed.
- rows (larger n): one iteration per kept box computes that box's IoU with every later
  candidate on contiguous 1-D slices (~15 calls) and marks the ones it suppresses.

Stopping at ``max_det`` kept boxes gives the same boxes as running to the end and
truncating, because a candidate's fate depends only on the candidates before it. Every
temporary lives in buffers sized once from ``capacity`` and ``matrix_limit``; a call
allocates no array memory.
"""

from __future__ import annotations

import numpy as np

from lsc.errors import LscInputError


class GreedyNMS:
    """Workspace for exact greedy class-aware NMS of up to ``capacity`` sorted candidates."""

    def __init__(self, capacity: int, max_det: int, iou_thres: float, matrix_limit: int = 512) -> None:
        if capacity < 1 or max_det < 1:
            raise LscInputError(f"NMS needs capacity >= 1 and max_det >= 1, got {capacity}, {max_det}")
        if not 0.0 <= iou_thres <= 1.0:
            raise LscInputError(f"iou_thres must be in [0, 1], got {iou_thres}")
        self.capacity = int(capacity)
        self.max_det = int(max_det)
        self.iou_thres = np.float32(iou_thres)
        self.keep = np.zeros(self.max_det, dtype=np.int64)
        self._removed = np.zeros(self.capacity, dtype=bool)
        self._t0 = np.zeros(self.capacity, dtype=np.float32)
        self._t1 = np.zeros(self.capacity, dtype=np.float32)
        self._t2 = np.zeros(self.capacity, dtype=np.float32)
        self._b0 = np.zeros(self.capacity, dtype=bool)
        self._b1 = np.zeros(self.capacity, dtype=bool)
        self.matrix_limit = max(0, min(int(matrix_limit), self.capacity))
        nn = self.matrix_limit * self.matrix_limit
        self._mat = [np.zeros(nn, dtype=np.float32) for _ in range(4)]
        self._cmat = [np.zeros(nn, dtype=np.int64) for _ in range(2)]
        self._sup = np.zeros(nn, dtype=bool)
        self._same = np.zeros(nn, dtype=bool)

    def run(self, x1, y1, x2, y2, area, classes, n: int) -> int:
        """Suppress among the first ``n`` sorted candidates; returns k, kept ranks in ``keep[:k]``.

        ``x1 .. area`` are float32 and ``classes`` int64 1-D arrays of length >= n.
        """
        if n > self.capacity:
            raise LscInputError(f"{n} NMS candidates exceed the workspace capacity {self.capacity}")
        if n == 0:
            return 0
        if n <= self.matrix_limit:
            return self._run_matrix(x1, y1, x2, y2, area, classes, n)
        return self._run_rows(x1, y1, x2, y2, area, classes, n)

    def _run_matrix(self, x1, y1, x2, y2, area, classes, n: int) -> int:
        A, B, C, D = (m[: n * n].reshape(n, n) for m in self._mat)
        sup = self._sup[: n * n].reshape(n, n)
        same = self._same[: n * n].reshape(n, n)
        np.copyto(A, x1[:n, None])
        np.copyto(B, x1[None, :n])
        np.maximum(A, B, out=A)  # xx1
        np.copyto(B, x2[:n, None])
        np.copyto(C, x2[None, :n])
        np.minimum(B, C, out=B)  # xx2
        np.subtract(B, A, out=A)
        np.maximum(A, 0.0, out=A)  # w
        np.copyto(B, y1[:n, None])
        np.copyto(C, y1[None, :n])
        np.maximum(B, C, out=B)  # yy1
        np.copyto(C, y2[:n, None])
        np.copyto(D, y2[None, :n])
        np.minimum(C, D, out=C)  # yy2
        np.subtract(C, B, out=C)
        np.maximum(C, 0.0, out=C)  # h
        np.multiply(A, C, out=A)  # inter
        np.copyto(B, area[None, :n])
        np.copyto(C, area[:n, None])
        np.add(B, C, out=B)
        np.subtract(B, A, out=B)  # union
        np.divide(A, B, out=A)  # IoU
        np.greater(A, self.iou_thres, out=sup)
        ca, cb = (m[: n * n].reshape(n, n) for m in self._cmat)
        np.copyto(ca, classes[:n, None])
        np.copyto(cb, classes[None, :n])
        np.equal(ca, cb, out=same)
        np.logical_and(sup, same, out=sup)
        keep = self.keep
        removed = self._removed
        removed[:n] = False
        k = 0
        i = 0
        while True:
            keep[k] = i
            k += 1
            s = i + 1
            if s >= n or k >= self.max_det:
                return k
            rest = removed[s:n]
            np.logical_or(rest, sup[i, s:n], out=rest)
            j = int(rest.argmin())
            if rest[j]:
                return k
            i = s + j

    def _run_rows(self, x1, y1, x2, y2, area, classes, n: int) -> int:
        keep = self.keep
        removed = self._removed
        removed[:n] = False
        thr = self.iou_thres
        k = 0
        i = 0
        while i < n and k < self.max_det:
            keep[k] = i
            k += 1
            s = i + 1
            if s >= n or k >= self.max_det:
                break
            m = n - s
            t0, t1, t2 = self._t0[:m], self._t1[:m], self._t2[:m]
            b0, b1 = self._b0[:m], self._b1[:m]
            np.maximum(x1[s:n], x1[i], out=t0)
            np.minimum(x2[s:n], x2[i], out=t1)
            np.subtract(t1, t0, out=t1)
            np.maximum(t1, 0.0, out=t1)  # w
            np.maximum(y1[s:n], y1[i], out=t0)
            np.minimum(y2[s:n], y2[i], out=t2)
            np.subtract(t2, t0, out=t2)
            np.maximum(t2, 0.0, out=t2)  # h
            np.multiply(t1, t2, out=t1)  # inter
            np.add(area[s:n], area[i], out=t2)
            np.subtract(t2, t1, out=t2)  # union
            np.divide(t1, t2, out=t1)  # IoU (NaN for 0/0)
            np.greater(t1, thr, out=b0)
            np.equal(classes[s:n], classes[i], out=b1)
            np.logical_and(b0, b1, out=b0)
            rest = removed[s:n]
            np.logical_or(rest, b0, out=rest)
            j = int(rest.argmin())
            if rest[j]:
                break
            i = s + j
        return k


def nms_indices(boxes_xyxy, scores, classes, iou_thres: float, max_det: int | None = None,
                matrix_limit: int = 512) -> np.ndarray:
    """Convenience (allocating) class-aware NMS: indices into the inputs, best score first.

    Sorts by score descending with a stable sort (ties: lower index first), then runs
    ``GreedyNMS``. Boxes are converted to float32, as in the post-processor.
    """
    boxes = np.asarray(boxes_xyxy, dtype=np.float32).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float32).reshape(-1)
    classes = np.asarray(classes, dtype=np.int64).reshape(-1)
    n = scores.shape[0]
    if boxes.shape[0] != n or classes.shape[0] != n:
        raise LscInputError(f"nms needs boxes (n,4), scores (n,), classes (n,); got {boxes.shape}, {scores.shape}, {classes.shape}")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    b = boxes[order]
    x1, y1, x2, y2 = (np.ascontiguousarray(b[:, c]) for c in range(4))
    area = (x2 - x1) * (y2 - y1)
    nms = GreedyNMS(n, n if max_det is None else max_det, iou_thres, matrix_limit=matrix_limit)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = nms.run(x1, y1, x2, y2, area, np.ascontiguousarray(classes[order]), n)
    return order[nms.keep[:k]].copy()
