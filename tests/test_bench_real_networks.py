"""The metrics of benchmarks/bench_real_networks.py (issue 13 items 7-8), whose figures
docs/calibration.md reports: the YOLOv8-detect decode + NMS, the detection F1, the pooled map
IoU, the photo split (no source on both sides) and the DPU-legality check of a QDQ model."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from tests.conftest import bench_module


@pytest.fixture(scope="module")
def rn():
    with bench_module("bench_real_networks") as mod:
        yield mod


def _output0(boxes, scores):
    """(1, 4 + nc, A) from per-anchor (cx, cy, w, h) and (nc,) score rows."""
    return np.concatenate([np.array(boxes, np.float32).T, np.array(scores, np.float32).T])[None]


def test_yolo_decode_thresholds_and_class_aware_nms(rn):
    out = _output0([(50, 50, 20, 20), (51, 50, 20, 20), (50, 50, 20, 20), (200, 200, 10, 10)],
                   [(0.9, 0.1), (0.8, 0.1), (0.1, 0.7), (0.2, 0.24)])
    dets = rn.yolo_decode(out)
    # anchor 1 overlaps anchor 0 (same class) and is suppressed; anchor 2 is class 1 and kept;
    # anchor 3's best score 0.24 is below conf 0.25
    assert [(c, round(s, 2)) for c, s, _ in dets] == [(0, 0.9), (1, 0.7)]
    np.testing.assert_allclose(dets[0][2], [40, 40, 60, 60])
    assert rn.yolo_decode(out, conf=0.95) == []


def test_detection_f1_matches_class_and_iou(rn):
    ref = _output0([(50, 50, 20, 20), (150, 150, 20, 20), (10, 10, 4, 4)],
                   [(0.9, 0.0), (0.0, 0.8), (0.1, 0.0)])
    same = rn.view_stats("yolo", [ref], [ref.copy()], (256, 256))
    assert (same["matched"], same["n_ref"], same["n_got"]) == (2, 2, 2)
    assert same["cos"] == [pytest.approx(1.0)] and same["score_cos"] == pytest.approx(1.0)
    # second box moved by 15 px (IoU 0.14 < 0.5), first box relabelled: nothing matches;
    # an extra detection in the quantized output adds to the denominator
    got = _output0([(50, 50, 20, 20), (165, 150, 20, 20), (10, 10, 4, 4)],
                   [(0.0, 0.9), (0.0, 0.8), (0.5, 0.0)])
    moved = rn.view_stats("yolo", [ref], [got], (256, 256))
    assert (moved["matched"], moved["n_ref"], moved["n_got"]) == (0, 2, 3)
    fid = rn.fidelity("yolo", [same, moved])
    assert fid["value"] == pytest.approx(2 * 2 / (4 + 5))
    assert rn.f1(0, 0, 0) == 1.0


def test_map_iou_is_pooled_over_views(rn):
    ref = [np.zeros((1, 1, 4, 4), np.float32), np.zeros((1, 1, 4, 4), np.float32)]
    got = [np.zeros((1, 1, 4, 4), np.float32), np.zeros((1, 1, 4, 4), np.float32)]
    ref[0][0, 0, :2, :2] = 0.9          # 4 text pixels
    got[0][0, 0, :2, :1] = 0.9          # 2 of them
    got[1][0, 0, 3, 3] = 0.31           # a view without FP32 text: 1 false pixel
    rows = [rn.view_stats("ocr", [r], [g], (4, 4)) for r, g in zip(ref, got)]
    assert [(r["inter"], r["union"]) for r in rows] == [(2, 4), (0, 1)]
    assert rn.fidelity("ocr", rows)["value"] == pytest.approx(2 / 5)
    assert rn.cosine(np.zeros(3), np.zeros(3)) == 1.0
    assert rn.cosine(np.zeros(3), np.ones(3)) == 0.0


def test_split_keeps_every_source_on_one_side(rn):
    s = rn.SPLIT
    assert not set(s.calib) & set(s.held_out)
    assert len(set(s.calib)) == len(s.calib) and len(set(s.held_out)) == len(s.held_out)
    # the stereo pair shows one scene: both on the same side
    assert ({"motorcycle_left.png", "motorcycle_right.png"} <= set(s.held_out)
            or not {"motorcycle_left.png", "motorcycle_right.png"} & set(s.held_out))
    shapes = {n: (300 + 10 * i, 400 + 7 * i) for i, n in enumerate(s.calib + s.held_out)}
    cal = rn.pick_views(s.calib, shapes, 16, seed=0)
    ev = rn.pick_views(s.held_out, shapes, 20, seed=0)
    assert len(cal) == 16 and len(ev) == 20
    assert {v.source for v in cal} == set(s.calib) and {v.source for v in ev} == set(s.held_out)
    assert len(set(cal)) == 16                      # no view twice
    assert cal == rn.pick_views(s.calib, shapes, 16, seed=0)    # seeded
    assert cal != rn.pick_views(s.calib, shapes, 16, seed=1)
    for v in cal + ev:
        h, w = shapes[v.source]
        y0, x0, y1, x1 = v.box
        assert 0 <= y0 < y1 <= h and 0 <= x0 < x1 <= w
        assert v.index > 0 or v.box == (0, 0, h, w)
        assert (y1 - y0) >= h // 2 - 1 and (x1 - x0) >= w // 2 - 1


def _qdq(scale, zp, zp_type=TensorProto.INT8, bias=False):
    """x -> Q -> DQ -> y, plus optionally an int32 bias DequantizeLinear (scale 2^-6)."""
    s = np.array(scale, np.float32)
    inits = [numpy_helper.from_array(s, "s"),
             helper.make_tensor("z", zp_type, list(np.shape(zp)), np.ravel(zp).tolist())]
    nodes = [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["q"], name="q"),
             helper.make_node("DequantizeLinear", ["q", "s", "z"], ["y"], name="dq")]
    outs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])]
    if bias:
        inits += [numpy_helper.from_array(np.array([3, -5], np.int32), "b"),
                  numpy_helper.from_array(np.array(2.0 ** -6, np.float32), "bs"),
                  numpy_helper.from_array(np.array(0, np.int32), "bz")]
        nodes.append(helper.make_node("DequantizeLinear", ["b", "bs", "bz"], ["bf"], name="bdq"))
        outs.append(helper.make_tensor_value_info("bf", TensorProto.FLOAT, [2]))
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2])],
                          outs, inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])


def test_dpu_legal_reads_the_qdq_scheme(rn):
    assert rn.dpu_legal(_qdq(2.0 ** -5, 0)) == (True, "")
    assert rn.dpu_legal(_qdq(2.0 ** -5, 0, bias=True)) == (True, "")
    assert rn.dpu_legal(_qdq(0.03, 0)) == (False, "float scales")
    assert rn.dpu_legal(_qdq([2.0 ** -5, 2.0 ** -4], [0, 0])) == (False, "per-channel scales")
    assert rn.dpu_legal(_qdq(2.0 ** -5, 3))[0] is False
    assert rn.dpu_legal(_qdq(2.0 ** -5, 0, TensorProto.UINT8)) == (False, "uint8 zero point")
    float_model = _qdq(2.0 ** -5, 0)
    del float_model.graph.node[:]
    assert rn.dpu_legal(float_model) == (False, "no QDQ (float)")
    onnx.checker.check_model(_qdq(2.0 ** -5, 0, bias=True))
