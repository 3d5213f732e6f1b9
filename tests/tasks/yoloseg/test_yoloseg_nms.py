"""Exact greedy class-aware NMS: equals a textbook loop and cv2.dnn.NMSBoxesBatched."""

from __future__ import annotations

import numpy as np
import pytest

from lsc.errors import LscInputError
from lsc.tasks.yoloseg.nms import GreedyNMS, nms_indices
from lsc.tasks.yoloseg.reference import cv2_nms, greedy_nms_loop


def random_boxes(rng, n, grid=50, levels=8, classes=3):
    """Integer-grid boxes (exact in float32 and float64), quantized scores (many ties)."""
    xy = rng.integers(0, grid, size=(n, 2))
    wh = rng.integers(1, grid // 2, size=(n, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1).astype(np.float32)
    scores = (rng.integers(1, levels + 1, size=n) / levels).astype(np.float32)
    cls = rng.integers(0, classes, size=n).astype(np.int64)
    return boxes, scores, cls


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("iou", [0.3, 0.5, 0.7])
def test_matches_loop_and_cv2(seed, iou):
    rng = np.random.default_rng(seed)
    boxes, scores, cls = random_boxes(rng, int(rng.integers(1, 120)))
    for limit in (0, 256):  # row strategy, matrix strategy
        ours = nms_indices(boxes, scores, cls, iou, matrix_limit=limit)
        np.testing.assert_array_equal(ours, greedy_nms_loop(boxes, scores, cls, iou))
        np.testing.assert_array_equal(ours, cv2_nms(boxes, scores, cls, iou))


def test_score_ties_keep_lower_index():
    boxes = np.array([[0, 0, 10, 10]] * 4 + [[100, 100, 110, 110]], dtype=np.float32)
    scores = np.array([0.5, 0.9, 0.9, 0.9, 0.9], dtype=np.float32)
    cls = np.zeros(5, dtype=np.int64)
    np.testing.assert_array_equal(nms_indices(boxes, scores, cls, 0.5), [1, 4])
    np.testing.assert_array_equal(cv2_nms(boxes, scores, cls, 0.5), [1, 4])


def test_class_aware_and_iou_exactly_at_threshold_is_kept():
    # IoU of [0,0,2,1] and [1,0,3,1] is 1/3; of [0,0,4,1] and [0,0,2,1] exactly 0.5
    boxes = np.array([[0, 0, 4, 1], [0, 0, 2, 1], [0, 0, 4, 1]], dtype=np.float32)
    scores = np.array([0.9, 0.8, 0.7], dtype=np.float32)
    np.testing.assert_array_equal(nms_indices(boxes, scores, np.array([0, 0, 1]), 0.5), [0, 1, 2])
    np.testing.assert_array_equal(nms_indices(boxes, scores, np.array([0, 0, 0]), 0.5), [0, 1])
    np.testing.assert_array_equal(nms_indices(boxes, scores, np.array([0, 0, 0]), 0.49), [0])


def test_max_det_is_prefix_of_full_result():
    rng = np.random.default_rng(3)
    boxes, scores, cls = random_boxes(rng, 300, grid=200)
    full = nms_indices(boxes, scores, cls, 0.5)
    assert full.size > 10
    np.testing.assert_array_equal(nms_indices(boxes, scores, cls, 0.5, max_det=7), full[:7])


def test_zero_area_boxes_are_kept_like_torchvision():
    boxes = np.array([[1, 1, 1, 1], [1, 1, 1, 1], [0, 0, 5, 5]], dtype=np.float32)
    scores = np.array([0.9, 0.8, 0.7], dtype=np.float32)
    cls = np.zeros(3, dtype=np.int64)
    np.testing.assert_array_equal(nms_indices(boxes, scores, cls, 0.5), greedy_nms_loop(boxes, scores, cls, 0.5))
    assert nms_indices(boxes, scores, cls, 0.5).tolist() == [0, 1, 2]


def test_bad_arguments():
    with pytest.raises(LscInputError):
        GreedyNMS(10, 5, 1.5)
    nms = GreedyNMS(4, 4, 0.5)
    z = np.zeros(8, dtype=np.float32)
    with pytest.raises(LscInputError):
        nms.run(z, z, z, z, z, np.zeros(8, dtype=np.int64), 8)
    with pytest.raises(LscInputError):
        nms_indices(np.zeros((3, 4)), np.zeros(2), np.zeros(3), 0.5)


@pytest.mark.parametrize("seed", range(4))
def test_matrix_and_row_strategies_agree(seed):
    rng = np.random.default_rng(100 + seed)
    boxes, scores, cls = random_boxes(rng, 200, grid=120)
    for max_det in (None, 5):
        rows = nms_indices(boxes, scores, cls, 0.5, max_det=max_det, matrix_limit=0)
        matrix = nms_indices(boxes, scores, cls, 0.5, max_det=max_det, matrix_limit=256)
        np.testing.assert_array_equal(rows, matrix)
        np.testing.assert_array_equal(rows, greedy_nms_loop(boxes, scores, cls, 0.5)[:max_det])
