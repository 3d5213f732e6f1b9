"""fold-shapes: Shape/Size of statically-shaped tensors → constants."""

from __future__ import annotations

import onnx
from onnx import parser

from equivalence import apply, assert_equivalent, op_types
from lsc.passes.fold_shapes import FoldShapes


def parse(text: str, opset: int = 17) -> onnx.ModelProto:
    return parser.parse_model(f'<ir_version: 8, opset_import: ["" : {opset}]>\n' + text)


def test_shape_size_and_sliced_shape_folded():
    m = parse("""
    g (float[2,3,4,5] x) => (float[2,3,4,5] y, int64[4] s, int64[2] t) {
        a = Relu(x)
        sh = Shape(a)
        tail = Shape<start = -2>(a)
        mid = Shape<start = 1, end = 3>(a)
        n = Size(a)
        one = Constant<value = int64[1] {1}>()
        nn = Reshape(n, one)
        t = Add(mid, tail)
        s = Mul(sh, nn)
        y = Reshape(a, sh)
    }""")
    out, recs = apply(m, FoldShapes())
    assert "Shape" not in op_types(out) and "Size" not in op_types(out)
    assert recs[0].stats["rules"] == {"Shape": 3, "Size": 1}
    assert_equivalent(m, out)


def test_dynamic_dim_not_folded():
    m = parse("""
    g (float[N,3] x) => (int64[2] s) {
        a = Relu(x)
        s = Shape(a)
    }""")
    out, recs = apply(m, FoldShapes())
    assert recs[0].changes == 0
    m2 = parse("""
    g (float[N,3] x) => (int64[2] s) {
        a = Relu(x)
        b = Shape(a)
        s = Identity(b)
    }""")
    out, recs = apply(m2, FoldShapes())
    assert op_types(out) == ["Relu", "Shape", "Identity"]
    assert "not static" in recs[0].stats["near_misses"][0]
    assert_equivalent(m2, out, dims={"N": 5})
