"""canonicalize-activations: HardSwish / HardSigmoid / Relu6 spellings and near misses."""

from __future__ import annotations

import onnx
import pytest
from onnx import parser

from equivalence import apply, assert_equivalent, op_types
from lsc.passes.canonicalize_activations import CanonicalizeActivations

CONSTS = """
        three = Constant<value = float {3}>()
        zero = Constant<value = float {0}>()
        six = Constant<value = float {6}>()
        sixth = Constant<value = float {0.16666667}>()
"""


def model(body: str, opset: int = 17, outputs: str = "float[1,4,5,5] y") -> onnx.ModelProto:
    return parser.parse_model(
        f'<ir_version: 8, opset_import: ["" : {opset}]>\n'
        f"g (float[1,4,5,5] inp) => ({outputs}) {{\n        x = Relu(inp)\n{CONSTS}{body}\n}}")


HARDSWISH_SPELLINGS = {
    "div-after-mul": """
        a = Add(x, three)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        y = Div(m, six)""",
    "mul-sixth-after-mul-swapped": """
        a = Add(three, x)
        c = Clip(a, zero, six)
        m = Mul(c, x)
        y = Mul(sixth, m)""",
    "div-before-mul": """
        a = Add(x, three)
        c = Clip(a, zero, six)
        h = Div(c, six)
        y = Mul(x, h)""",
    "mul-sixth-before-mul": """
        a = Add(x, three)
        c = Clip(a, zero, six)
        h = Mul(c, sixth)
        y = Mul(h, x)""",
    "minmax-relu6": """
        a = Add(x, three)
        lo = Max(a, zero)
        c = Min(lo, six)
        m = Mul(x, c)
        y = Div(m, six)""",
    "maxmin-relu6": """
        a = Add(x, three)
        hi = Min(six, a)
        c = Max(zero, hi)
        h = Div(c, six)
        y = Mul(x, h)""",
    "hardsigmoid": """
        h = HardSigmoid<alpha = 0.16666667, beta = 0.5>(x)
        y = Mul(x, h)""",
}


@pytest.mark.parametrize("opset", [17, 21])
@pytest.mark.parametrize("spelling", sorted(HARDSWISH_SPELLINGS))
def test_every_hardswish_spelling_becomes_hardswish(spelling, opset):
    m = model(HARDSWISH_SPELLINGS[spelling], opset)
    out, recs = apply(m, CanonicalizeActivations())
    assert op_types(out) == ["Relu", "HardSwish"], op_types(out)
    assert out.graph.node[-1].output[0] == "y"
    assert_equivalent(m, out, scale=4.0)


def test_hardsigmoid_spelled_with_clip_becomes_hardsigmoid_gate_kept():
    m = model("""
        g = Relu(x)
        a = Add(g, three)
        c = Clip(a, zero, six)
        h = Div(c, six)
        y = Mul(x, h)""")
    out, recs = apply(m, CanonicalizeActivations())
    assert op_types(out) == ["Relu", "Relu", "HardSigmoid", "Mul"]
    hs = out.graph.node[2]
    assert abs(hs.attribute[0].f - 1 / 6) < 1e-7 and hs.attribute[1].f == 0.5
    assert recs[0].stats["rules"]["hardsigmoid"] == 1
    assert_equivalent(m, out, scale=4.0)


def test_relu6_minmax_becomes_clip_and_clip06_kept():
    m = model("""
        lo = Max(x, zero)
        r = Min(lo, six)
        y = Clip(r, zero, six)""")
    out, recs = apply(m, CanonicalizeActivations())
    assert [t for t in op_types(out) if t != "Constant"] == ["Relu", "Clip", "Clip"]
    assert recs[0].stats["rules"]["relu6-minmax"] == 1
    assert_equivalent(m, out, scale=8.0)


def test_per_rule_counts():
    m = model("""
        a = Add(x, three)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        y1 = Div(m, six)
        b = Add(y1, three)
        d = Clip(b, zero, six)
        y = Div(d, six)""")
    out, recs = apply(m, CanonicalizeActivations())
    assert op_types(out) == ["Relu", "HardSwish", "HardSigmoid"]
    assert recs[0].stats["rules"] == {"relu6-minmax": 0, "hardsigmoid": 1,
                                      "hardswish-product": 1, "hardswish-hardsigmoid": 0}
    assert_equivalent(m, out, scale=4.0)


NEAR_MISSES = {
    "clip-other-bounds": ("""
        a = Add(x, three)
        c = Clip(a, zero, three)
        m = Mul(x, c)
        y = Div(m, six)""", "not (0, 6)"),
    "add-not-three": ("""
        a = Add(x, six)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        y = Div(m, six)""", "is not 3"),
    "shared-clip": ("""
        a = Add(x, three)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        d = Div(m, six)
        y = Add(d, c)""", "other consumers"),
    "shared-product": ("""
        a = Add(x, three)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        d = Div(m, six)
        y = Add(d, m)""", "other consumers"),
    "other-tensor": ("""
        z = Sigmoid(x)
        a = Add(z, three)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        y = Div(m, six)""", "not the Clip's x"),
    "hardsigmoid-default-alpha": ("""
        h = HardSigmoid(x)
        y = Mul(x, h)""", "alpha=0.2"),
    "shared-hardsigmoid": ("""
        h = HardSigmoid<alpha = 0.16666667, beta = 0.5>(x)
        m = Mul(x, h)
        y = Add(m, h)""", "other consumers"),
}


@pytest.mark.parametrize("case", sorted(NEAR_MISSES))
def test_near_misses_not_rewritten(case):
    body, reason = NEAR_MISSES[case]
    m = model(body)
    out, recs = apply(m, CanonicalizeActivations())
    assert "HardSwish" not in op_types(out)
    misses = [s for v in recs[0].stats.get("near_misses", {}).values() for s in v]
    assert any(reason in s for s in misses), misses
    assert_equivalent(m, out, scale=4.0)


def test_intermediate_graph_output_not_rewritten():
    m = model("""
        a = Add(x, three)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        y = Div(m, six)""", outputs="float[1,4,5,5] y, float[1,4,5,5] c")
    out, _ = apply(m, CanonicalizeActivations())
    assert "HardSwish" not in op_types(out)
    assert_equivalent(m, out, scale=4.0)


def test_rank_raising_constant_not_matched():
    # a [1,1,1,1,1] "3" broadcasts the rank-4 x to rank 5: not the same as HardSwish(x)
    m = parser.parse_model("""<ir_version: 8, opset_import: ["" : 17]>
    g (float[2,3] x) => (float[1,1,1,2,3] y) {
        three = Constant<value = float[1,1,1,1,1] {3}>()
        zero = Constant<value = float {0}>()
        six = Constant<value = float {6}>()
        a = Add(x, three)
        c = Clip(a, zero, six)
        m = Mul(x, c)
        y = Div(m, six)
    }""")
    out, _ = apply(m, CanonicalizeActivations())
    assert "HardSwish" not in op_types(out)
    assert_equivalent(m, out, scale=4.0)
