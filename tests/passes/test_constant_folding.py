"""fold-constants: shape arithmetic, anchors, size limit, Expand no-op, Constant → initializer."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import helper, parser

from equivalence import apply, assert_equivalent, op_types
from lsc.passes.constant_folding import FoldConstants

SHAPE_OPS = {"Shape", "Gather", "Range", "Expand", "ConstantOfShape", "Unsqueeze", "Squeeze",
             "Concat", "Cast"}


def parse(text: str, opset: int = 17) -> onnx.ModelProto:
    return parser.parse_model(f'<ir_version: 8, opset_import: ["" : {opset}]>\n' + text)


ANCHORS = """
g (float[1,8,4,6] feat) => (float[1,2,24] out, float[24,2] anchors, float[24,1] strides) {
    sh = Shape(feat)
    i2 = Constant<value = int64 {2}>()
    i3 = Constant<value = int64 {3}>()
    h = Gather<axis = 0>(sh, i2)
    w = Gather<axis = 0>(sh, i3)
    hf = Cast<to = 1>(h)
    wf = Cast<to = 1>(w)
    zero = Constant<value = float {0}>()
    one = Constant<value = float {1}>()
    half = Constant<value = float {0.5}>()
    rx = Range(zero, wf, one)
    ry = Range(zero, hf, one)
    sx = Add(rx, half)
    sy = Add(ry, half)
    ax0 = Constant<value = int64[1] {0}>()
    ax1 = Constant<value = int64[1] {1}>()
    h1 = Unsqueeze(h, ax0)
    w1 = Unsqueeze(w, ax0)
    hw = Concat<axis = 0>(h1, w1)
    syc = Unsqueeze(sy, ax1)
    sxr = Unsqueeze(sx, ax0)
    gy = Expand(syc, hw)
    gx = Expand(sxr, hw)
    axm = Constant<value = int64[1] {-1}>()
    gx3 = Unsqueeze(gx, axm)
    gy3 = Unsqueeze(gy, axm)
    st = Concat<axis = -1>(gx3, gy3)
    hwn = Mul(h1, w1)
    two = Constant<value = int64[1] {2}>()
    flat = Concat<axis = 0>(hwn, two)
    anchors = Reshape(st, flat)
    oneshape = Constant<value = int64[1] {1}>()
    fs = Concat<axis = 0>(hwn, oneshape)
    strides = ConstantOfShape<value = float[1] {8}>(fs)
    at = Transpose<perm = [1, 0]>(anchors)
    at1 = Unsqueeze(at, ax0)
    c2 = Constant<value = int64[1] {2}>()
    nb = Shape(feat)
    nb0 = Slice(nb, ax0, ax1)
    c8 = Constant<value = int64[1] {8}>()
    k = Concat<axis = 0>(nb0, c8, hwn)
    fr = Reshape(feat, k)
    fr2 = Slice(fr, ax0, c2, ax1)
    st2 = Transpose<perm = [1, 0]>(strides)
    prod = Mul(fr2, st2)
    out = Add(prod, at1)
}
"""


def test_yolo_anchor_generation_folds_completely():
    m = parse(ANCHORS)
    out, recs = apply(m, FoldConstants())
    remaining = [n.op_type for n in out.graph.node]
    assert not SHAPE_OPS & set(remaining), remaining
    assert "Reshape" in remaining  # Reshape of the non-constant feature map is a real op
    folded = recs[0].stats["folded_ops"]
    for op in ("Gather", "Range", "Expand", "ConstantOfShape", "Unsqueeze", "Concat", "Cast"):
        assert folded.get(op, 0) >= 1, (op, folded)
    assert recs[0].stats["rules"]["shape"] == 2
    assert {n.output[0] for n in out.graph.node if n.op_type == "Constant"} == {"anchors",
                                                                                "strides"}
    # the folded graph outputs stay graph outputs, produced by Constant nodes
    assert [o.name for o in out.graph.output] == ["out", "anchors", "strides"]
    assert_equivalent(m, out)


def test_constants_become_initializers_and_arithmetic_folds():
    m = parse("""
    g (float[2,3] x) => (float[2,3] y) {
        a = Constant<value = float[3] {1, 2, 3}>()
        b = Constant<value = float {2}>()
        c = Div(a, b)
        d = Sub(c, b)
        e = Mul(d, a)
        i = Constant<value = int64[1] {-1}>()
        j = Constant<value = int64[1] {0}>()
        sq = Unsqueeze(e, j)
        y = Add(x, sq)
    }""")
    out, recs = apply(m, FoldConstants())
    assert op_types(out) == ["Add"]
    assert recs[0].stats["rules"]["constant-to-initializer"] == 4
    assert_equivalent(m, out)


def test_integer_division_truncates_like_ort():
    m = parse("""
    g (int64[2] x) => (int64[2] y) {
        a = Constant<value = int64[2] {-7, 7}>()
        b = Constant<value = int64 {2}>()
        c = Div(a, b)
        y = Add(x, c)
    }""")
    out, _ = apply(m, FoldConstants())
    assert op_types(out) == ["Add"]
    assert_equivalent(m, out)


def test_big_expand_folded_but_over_limit_skipped_with_reason():
    text = """
    g (float[64,1024] x) => (float[64,1024] y) {
        v = Constant<value = float[1,1024] {%s}>()
        s = Constant<value = int64[2] {64, 1024}>()
        e = Expand(v, s)
        y = Add(x, e)
    }""" % ", ".join(["0.5"] * 1024)
    m = parse(text)
    out, recs = apply(m, FoldConstants())
    assert "Expand" not in op_types(out)  # 256 KiB result from a 4 KiB constant: folded
    assert_equivalent(m, out)
    out, recs = apply(m, FoldConstants(), options={"fold_constants_max_bytes": 100_000})
    assert "Expand" in op_types(out)
    assert any("exceeds 100000" in s for s in recs[0].stats["skipped"])
    assert_equivalent(m, out)


def test_expand_of_tensor_to_own_shape_removed_real_expand_and_reshape_kept():
    m = parse("""
    g (float[2,1,4] x) => (float[2,1,4] y, float[2,3,4] z, float[8] w) {
        a = Relu(x)
        s = Constant<value = int64[3] {2, 1, 4}>()
        s1 = Constant<value = int64[1] {1}>()
        y = Expand(a, s1)
        b = Expand(a, s)
        t = Constant<value = int64[3] {2, 3, 4}>()
        z = Expand(b, t)
        f = Constant<value = int64[1] {8}>()
        w = Reshape(b, f)
    }""")
    out, recs = apply(m, FoldConstants())
    assert op_types(out) == ["Relu", "Expand", "Reshape"]
    assert recs[0].stats["rules"]["expand-noop"] == 2
    assert [o.name for o in out.graph.output] == ["y", "z", "w"]
    assert_equivalent(m, out)


def test_random_ops_never_folded():
    m = parse("""
    g (float[3] x) => (float[3] y) {
        r = RandomUniform<shape = [3], seed = 1.0>()
        y = Add(x, r)
    }""")
    out, recs = apply(m, FoldConstants())
    assert "RandomUniform" in op_types(out)
    assert recs[0].changes == 0


@pytest.mark.parametrize("opset", [17, 18, 21])
def test_squeeze_and_reduce_axes_inputs_across_opsets(opset):
    # ReduceMean takes axes as an attribute before 18 and as an input from 18 on.
    reduce = ("ReduceMean<axes = [0], keepdims = 0>(v)" if opset < 18
              else "ReduceMean<keepdims = 0>(v, ax)")
    m = parse(f"""
    g (float[3] x) => (float[3] y) {{
        v = Constant<value = float[1,3] {{1, 2, 3}}>()
        ax = Constant<value = int64[1] {{0}}>()
        q = Squeeze(v, ax)
        r = {reduce}
        s = Add(q, r)
        y = Add(x, s)
    }}""", opset)
    out, recs = apply(m, FoldConstants())
    assert op_types(out) == ["Add"]
    assert_equivalent(m, out)


def test_shape_of_unknown_dim_reinferred_after_folding():
    # The Reshape's target becomes constant only after folding; its output shape (and the
    # Shape node after it) is then static: the next iteration re-infers and folds it.
    m = parse("""
    g (float[2,6] x) => (float[3,4] y) {
        a = Constant<value = int64[1] {3}>()
        b = Constant<value = int64[1] {4}>()
        s = Concat<axis = 0>(a, b)
        r = Reshape(x, s)
        sh = Shape(r)
        y = Reshape(r, sh)
    }""")
    model = helper.make_model(m.graph, opset_imports=m.opset_import, ir_version=8)
    out, recs = apply(model, FoldConstants())
    assert "Shape" not in op_types(out)
    assert_equivalent(model, out)


def test_folded_values_match_reference_numpy():
    m = parse("""
    g (float[4] x) => (float[4] y) {
        s = Constant<value = float {0}>()
        e = Constant<value = float {4}>()
        d = Constant<value = float {1}>()
        r = Range(s, e, d)
        y = Mul(x, r)
    }""")
    out, _ = apply(m, FoldConstants())
    init = {t.name: onnx.numpy_helper.to_array(t) for t in out.graph.initializer}
    mul = out.graph.node[0]
    np.testing.assert_array_equal(init[mul.input[1]], np.arange(4, dtype=np.float32))


def test_sequence_results_not_folded():
    m = parse("""
    g (float[3] x) => (float[3] y) {
        a = Constant<value = float[3] {1, 2, 3}>()
        s = SequenceConstruct(a, a)
        i = Constant<value = int64 {1}>()
        t = SequenceAt(s, i)
        y = Add(x, t)
    }""")
    out, recs = apply(m, FoldConstants())
    assert "SequenceConstruct" in op_types(out)
    assert any(s.startswith("SequenceConstruct") for s in recs[0].stats["skipped"])
    assert_equivalent(m, out)


def test_conv_of_constants_folded_with_ort():
    m = parse("""
    g (float[1,2,4,4] x) => (float[1,2,4,4] y) {
        c = Constant<value = float[1,1,4,4] {1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16}>()
        w = Constant<value = float[2,1,3,3] {1,0,1,0,1,0,1,0,1, 2,1,0,0,1,2,1,0,1}>()
        k = Conv<pads = [1, 1, 1, 1]>(c, w)
        y = Add(x, k)
    }""")
    out, recs = apply(m, FoldConstants())
    assert op_types(out) == ["Add"]
    assert recs[0].stats["folded_ops"] == {"Conv": 1}
    assert_equivalent(m, out)


def test_shapes_propagated_within_one_sweep_without_value_info():
    m = parse("""
    g (float[2,6] x) => (float[3,4] y) {
        a = Constant<value = int64[1] {3}>()
        b = Constant<value = int64[1] {4}>()
        s = Concat<axis = 0>(a, b)
        r = Reshape(x, s)
        t = Transpose<perm = [1, 0]>(r)
        sh = Shape(t)
        k = Constant<value = int64[1] {0}>()
        d0 = Gather<axis = 0>(sh, k)
        y = Reshape(r, s)
    }""")
    assert not m.graph.value_info  # nothing inferred: the pass must find t's shape itself
    from lsc.passes.base import PassContext

    result = FoldConstants().run(m, PassContext())
    assert result.stats["rules"]["shape"] == 1
    assert "Shape" not in op_types(result.model) and "Gather" not in op_types(result.model)
