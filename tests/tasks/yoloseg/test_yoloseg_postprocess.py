"""YoloSegPostprocessor: equals the straightforward pipeline, deterministic, allocation-free."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from lsc.errors import LscInputError
from lsc.tasks.yoloseg.postprocess import YoloSegPostprocessor, anchor_count
from lsc.tasks.yoloseg.reference import reference_postprocess
from lsc.tasks.yoloseg.synthetic import synthetic_raw_outputs


def assert_same(ours, ref):
    np.testing.assert_array_equal(ours.boxes, ref.boxes)
    np.testing.assert_array_equal(ours.scores, ref.scores)
    np.testing.assert_array_equal(ours.classes, ref.classes)
    assert ours.masks.shape == ref.masks.shape and ours.masks.dtype == bool
    diff = ours.masks != ref.masks
    assert diff.sum() <= 2  # float32 GEMM-vs-GEMV rounding can only flip pixels at p = 0.5 +- ulp


@pytest.mark.parametrize("input_hw,nc,nms", [((64, 64), 3, "greedy"), ((128, 96), 5, "greedy"), ((160, 160), 80, "cv2")])
def test_equals_reference_pipeline(input_hw, nc, nms):
    for seed in range(2):
        o0, o1 = synthetic_raw_outputs(input_hw, num_classes=nc, num_objects=6, cluster=8, weak_fraction=0.03, seed=seed)
        pp = YoloSegPostprocessor(input_hw, nc, conf_thres=0.25, iou_thres=0.6)
        ours = pp(o0, o1)
        ref = reference_postprocess(o0, o1, input_hw, nc, conf_thres=0.25, iou_thres=0.6, nms=nms)
        assert len(ours) > 3
        assert_same(ours, ref)


def test_max_det_and_max_candidates():
    hw = (64, 64)
    o0, o1 = synthetic_raw_outputs(hw, num_classes=3, num_objects=8, cluster=6, weak_fraction=0.1, seed=4)
    for max_det, max_cand in [(5, None), (100, 20), (3, 7)]:
        ours = YoloSegPostprocessor(hw, 3, max_det=max_det, max_candidates=max_cand)(o0, o1)
        ref = reference_postprocess(o0, o1, hw, 3, max_det=max_det, max_candidates=max_cand or 30000, nms="greedy")
        assert_same(ours, ref)
        assert len(ours) <= max_det


def test_score_ties_break_by_anchor_index():
    hw = (32, 32)
    nc, nm = 2, 4
    A = anchor_count(hw)
    o0 = np.zeros((1, 4 + nc + nm, A), np.float32)
    o1 = np.ones((1, nm, 8, 8), np.float32)
    o0[0, 0:4, :] = np.array([16, 16, 8, 8], np.float32)[:, None]  # every anchor: the same box
    o0[0, 4, [3, 7, 11]] = 0.8  # equal best scores
    o0[0, 4 + nc, :] = np.arange(A, dtype=np.float32)  # coefficients tell anchors apart
    det = YoloSegPostprocessor(hw, nc, num_masks=nm)(o0, o1)
    assert len(det) == 1 and det.scores[0] == np.float32(0.8)
    ref = reference_postprocess(o0, o1, hw, nc, nms="cv2")
    assert_same(det, ref)


def test_deterministic_and_views_are_reused():
    hw = (128, 128)
    frames = [synthetic_raw_outputs(hw, num_classes=4, num_objects=10, seed=s) for s in range(2)]
    pp = YoloSegPostprocessor(hw, 4)
    first = pp(*frames[0]).copy()
    view = pp(*frames[1])
    again = pp(*frames[0])
    for name in ("boxes", "scores", "classes", "masks"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    # a moved copy of the input and a fresh instance give identical arrays too
    moved = [np.array(a, copy=True) for a in frames[0]]
    fresh = YoloSegPostprocessor(hw, 4)(*moved)
    for name in ("boxes", "scores", "classes", "masks"):
        np.testing.assert_array_equal(getattr(fresh, name), getattr(first, name))
    assert np.shares_memory(view.masks, again.masks)


@pytest.mark.parametrize("matrix_limit", [512, 0])  # both NMS strategies
def test_allocation_free_after_warm_up(matrix_limit):
    hw = (320, 320)
    frames = [synthetic_raw_outputs(hw, num_classes=80, num_objects=n, seed=n) for n in (3, 25, 12)]
    frames.append((np.zeros_like(frames[0][0]), frames[0][1]))  # no candidates at all
    pp = YoloSegPostprocessor(hw, 80, nms_matrix_limit=matrix_limit)
    for f in frames:
        pp(*f)
    buffers = pp._masks.masks.nbytes
    tracemalloc.start()
    try:
        for f in frames:
            tracemalloc.reset_peak()
            before, _ = tracemalloc.get_traced_memory()
            det = pp(*f)
            after, peak = tracemalloc.get_traced_memory()
            del det
            # only a few transient Python view objects (~100 B each): < 8 KiB vs ~10 MB of buffers
            assert peak - before < 8192, peak - before
            assert after - before < 2048, after - before
    finally:
        tracemalloc.stop()
    assert buffers == 100 * 320 * 320


def test_empty_and_bad_inputs():
    hw = (64, 64)
    o0, o1 = synthetic_raw_outputs(hw, num_classes=3, seed=0)
    pp = YoloSegPostprocessor(hw, 3)
    empty = pp(np.zeros_like(o0), o1)
    assert len(empty) == 0 and empty.boxes.shape == (0, 4) and empty.masks.shape == (0, 64, 64)
    np.testing.assert_array_equal(pp(o0.astype(np.float64), o1).boxes, pp(o0, o1).copy().boxes)
    with pytest.raises(LscInputError, match="output0"):
        pp(o0[:, :-1], o1)
    with pytest.raises(LscInputError, match="output1"):
        pp(o0, o1[:, :, :-1])
    with pytest.raises(LscInputError):
        YoloSegPostprocessor(hw, 3, conf_thres=1.5)


def test_on_a_real_yolov8_seg_forward():
    """The contract with lsc.models.yolov8_seg: its raw outputs go straight in."""
    torch = pytest.importorskip("torch")
    from lsc.models.yolov8_seg import YOLOv8Seg

    hw = (64, 64)
    with torch.random.fork_rng():
        torch.manual_seed(0)  # default init is enough: only the output format matters here
        model = YOLOv8Seg(nc=4, width=0.0625, depth=0.33, max_ch=1024, act="silu", attention=None, gate="sigmoid").eval()
        x = torch.rand(1, 3, *hw)
    with torch.no_grad():
        o0, o1 = (t.numpy() for t in model(x))
    ours = YoloSegPostprocessor(hw, 4, conf_thres=0.01)(o0, o1)
    ref = reference_postprocess(o0, o1, hw, 4, conf_thres=0.01, nms="cv2")
    assert len(ours) > 0
    assert_same(ours, ref)
