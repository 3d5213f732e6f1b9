"""The task metrics of benchmarks/bench_legalize.py (issue 12), whose figures docs/passes.md
reports: the pooled output rel-L2, PicoDet's decode as rapid-layout's PPPostProcess does it, the
detection matching and the PP-OCR map IoU."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import bench_module


@pytest.fixture(scope="module")
def bl():
    with bench_module("bench_legalize") as mod:
        yield mod


def test_rel_l2_survives_an_all_zero_reference_image(bl):
    """Regression: PP-OCR's sigmoid map is exactly 0.0 in float32 on a frame without text; the
    earlier mean of per-image ratios ‖INT8 − FP32‖ / (‖FP32‖ + 1e-30) turned the one INT8
    pixel at 2^-24 of such a frame into 6e22 ("the --no-legalize model diverges")."""
    ref = [np.zeros((1, 1, 4, 4), np.float32), np.full((1, 1, 4, 4), 0.5, np.float32)]
    got = [np.zeros((1, 1, 4, 4), np.float32), np.full((1, 1, 4, 4), 0.5, np.float32)]
    got[0][0, 0, 0, 0] = 5.9604645e-08
    got[1][0, 0, 0, 0] = 0.6
    err2 = np.array([sum(float(np.sum((g.astype(np.float64) - r) ** 2)) for r, g in zip(ref, got))])
    ref2 = np.array([sum(float(np.sum(r.astype(np.float64) ** 2)) for r in ref)])
    v = bl.rel_l2(err2, ref2)
    assert v == pytest.approx(np.sqrt((5.9604645e-08 ** 2 + 0.1 ** 2) / (16 * 0.25)), rel=1e-6)
    assert v < 0.06
    assert np.isnan(bl.rel_l2(np.array([1.0]), np.array([0.0])))   # no reference energy at all


def _pico_outputs(hw=(128, 96)):
    """4 score levels (N x 10) and 4 DFL levels (N x 32) for an (H, W) input, all zero-ish."""
    outs_s, outs_d = [], []
    for s in (8, 16, 32, 64):
        n = len(np.arange(hw[0] / s)) * len(np.arange(hw[1] / s))
        outs_s.append(np.full((1, n, 10), 0.01, np.float32))
        outs_d.append(np.zeros((1, n, 32), np.float32))
    return outs_s, outs_d


def _one_hot_sides(d, row, bins):
    for side, b in enumerate(bins):
        d[0, row, side * 8:(side + 1) * 8] = -50.0
        d[0, row, side * 8 + b] = 50.0


def test_picodet_decode_box_class_and_nms(bl):
    hw = (128, 96)                                # 16 x 12 anchors at stride 8
    sc, di = _pico_outputs(hw)
    r, c = 5, 7                                   # anchor row 5, column 7: centre (60, 44)
    k = r * 12 + c
    sc[0][0, k, 3] = 0.9
    _one_hot_sides(di[0], k, (2, 1, 3, 4))        # left 2, top 1, right 3, bottom 4 (x stride)
    sc[0][0, k + 1, 3] = 0.8                      # the next anchor, same box shifted by 8 px
    _one_hot_sides(di[0], k + 1, (3, 1, 2, 4))   # → the same box: suppressed by NMS
    sc[0][0, k + 2, 6] = 0.7                      # another class on the same place: kept
    _one_hot_sides(di[0], k + 2, (4, 1, 1, 4))
    sc[1][0, 0, 0] = 0.4                          # below the 0.5 score threshold: dropped
    dets = bl.picodet_decode(sc + di, hw)
    assert [(d[0], round(d[1], 2)) for d in dets] == [(3, 0.9), (6, 0.7)]
    assert np.allclose(dets[0][2], [60 - 16, 44 - 8, 60 + 24, 44 + 32])
    assert np.allclose(dets[1][2], [76 - 32, 44 - 8, 76 + 8, 44 + 32])


def test_picodet_decode_clips_to_the_input(bl):
    hw = (128, 96)
    sc, di = _pico_outputs(hw)
    sc[0][0, 0, 1] = 0.95                         # anchor (0, 0), centre (4, 4)
    _one_hot_sides(di[0], 0, (7, 7, 1, 1))
    (det,) = bl.picodet_decode(sc + di, hw)
    assert np.allclose(det[2], [0, 0, 12, 12])


def test_detection_matching(bl):
    box = np.array([10.0, 10.0, 50.0, 50.0])
    ref = [(0, 0.9, box), (1, 0.8, box)]
    assert bl.match(ref, ref) == 2
    shifted = box + np.array([15.0, 0, 15.0, 0])   # IoU 25/55 < 0.5
    assert bl.match(ref, [(0, 0.9, shifted), (1, 0.8, box)]) == 1
    assert bl.match(ref, [(1, 0.9, box)]) == 1      # the class must agree; one box matches once
    rows = [{"matched": 1, "n_fp": 2, "n_q": 1}, {"matched": 2, "n_fp": 2, "n_q": 3}]
    assert bl.task_value("picodet", rows) == pytest.approx(2 * 3 / 8)


def test_map_iou(bl):
    a = np.zeros((1, 1, 4, 4), np.float32)
    b = np.zeros_like(a)
    a[0, 0, :2] = 0.9                              # 8 pixels
    b[0, 0, 1:3] = 0.31                            # 8 pixels, 4 shared
    assert bl.map_iou(a, b) == (4, 12)
    b[0, 0, 1:3] = 0.3                             # not above the 0.3 threshold
    assert bl.map_iou(a, b) == (0, 8)
