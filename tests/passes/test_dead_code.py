"""eliminate-dead-code: unreachable nodes, unused initializers, stale value_info."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper, parser

from equivalence import apply, assert_equivalent, op_types
from lsc.passes.dead_code import EliminateDeadCode, eliminate_dead_code


def test_dead_branch_unused_initializer_and_value_info_removed():
    m = parser.parse_model("""<ir_version: 8, opset_import: ["" : 17]>
    g (float[2,3] x, float[2,3] unused_in) => (float[2,3] y) {
        a = Relu(x)
        dead1 = Sigmoid(a)
        dead2 = Tanh(dead1)
        y = Abs(a)
    }""")
    m.graph.initializer.append(numpy_helper.from_array(np.ones(3, np.float32), "w_unused"))
    m.graph.value_info.append(helper.make_tensor_value_info("gone", TensorProto.FLOAT, [2]))
    out, recs = apply(m, EliminateDeadCode())
    assert op_types(out) == ["Relu", "Abs"]
    assert not out.graph.initializer
    assert [i.name for i in out.graph.input] == ["x", "unused_in"]  # the interface stays
    assert recs[0].stats["removed"]["nodes"] == 2
    assert recs[0].stats["removed"]["initializers"] == 1
    assert_equivalent(m, out)


def test_value_info_of_removed_tensors_dropped_live_kept():
    m = parser.parse_model("""<ir_version: 8, opset_import: ["" : 17]>
    g (float[2] x) => (float[2] y) {
        a = Relu(x)
        d = Neg(x)
        y = Abs(a)
    }""")
    m = onnx.shape_inference.infer_shapes(m)
    removed = eliminate_dead_code(m.graph)
    assert removed == {"nodes": 1, "initializers": 0, "value_info": 1}
    assert [v.name for v in m.graph.value_info] == ["a"]


def test_multi_output_node_kept_when_one_output_used_and_nothing_else_changes():
    m = parser.parse_model("""<ir_version: 8, opset_import: ["" : 17]>
    g (float[4] x) => (float[2] y) {
        a, b = Split<axis = 0>(x)
        y = Relu(b)
    }""")
    out, recs = apply(m, EliminateDeadCode())
    assert op_types(out) == ["Split", "Relu"]
    assert recs[0].changes == 0
    assert_equivalent(m, out)


def test_initializer_read_only_by_dead_node_goes_shared_one_stays():
    m = parser.parse_model("""<ir_version: 8, opset_import: ["" : 17]>
    g (float[3] x) => (float[3] y) <float[3] w = {1, 2, 3}, float[3] v = {4, 5, 6}> {
        y = Add(x, w)
        d = Mul(x, v)
        e = Mul(d, w)
    }""")
    out, _ = apply(m, EliminateDeadCode())
    assert [t.name for t in out.graph.initializer] == ["w"]
    assert_equivalent(m, out)
