"""remove-identity: Identity, inference Dropout, no-op Cast, no-op Reshape."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import parser

from equivalence import apply, assert_equivalent, op_types
from lsc.passes.remove_identity import RemoveIdentity, resolve_reshape


def parse(text: str, opset: int = 17) -> onnx.ModelProto:
    return parser.parse_model(f'<ir_version: 8, opset_import: ["" : {opset}]>\n' + text)


def test_identity_chain_removed_and_graph_output_name_kept():
    m = parse("""
    g (float[2,3] x) => (float[2,3] y, float[2,3] z) {
        a = Relu(x)
        b = Identity(a)
        c = Identity(b)
        y = Identity(c)
        z = Sigmoid(b)
    }""")
    out, recs = apply(m, RemoveIdentity())
    assert "Identity" not in op_types(out)
    assert [o.name for o in out.graph.output] == ["y", "z"]
    assert recs[0].stats["rules"]["identity"] == 3
    assert_equivalent(m, out)


def test_identity_of_graph_input_to_output_stays():
    m = parse("""
    g (float[4] x) => (float[4] y) {
        y = Identity(x)
    }""")
    out, recs = apply(m, RemoveIdentity())
    assert op_types(out) == ["Identity"]
    assert recs[0].changes == 0
    assert "graph input" in recs[0].stats["near_misses"][0]


def test_identity_between_two_graph_outputs_stays():
    m = parse("""
    g (float[4] x) => (float[4] a, float[4] y) {
        a = Relu(x)
        y = Identity(a)
    }""")
    out, _ = apply(m, RemoveIdentity())
    assert op_types(out) == ["Relu", "Identity"]
    assert_equivalent(m, out)


@pytest.mark.parametrize("opset", [17, 21])
def test_dropout_inference_removed(opset):
    m = parse("""
    g (float[2,8] x) => (float[2,8] y) {
        r = Constant<value = float {0.5}>()
        t = Constant<value = bool {0}>()
        d = Dropout(x, r, t)
        y = Relu(d)
    }""", opset)
    out, recs = apply(m, RemoveIdentity())
    assert "Dropout" not in op_types(out)
    assert recs[0].stats["rules"]["dropout"] == 1
    assert_equivalent(m, out)


def test_dropout_with_unused_mask_removed_but_used_mask_or_training_stays():
    unused = parse("""
    g (float[2,8] x) => (float[2,8] y) {
        d, mask = Dropout(x)
        y = Relu(d)
    }""")
    out, _ = apply(unused, RemoveIdentity())
    assert op_types(out) == ["Relu"]
    assert_equivalent(unused, out)
    used = parse("""
    g (float[2,8] x) => (float[2,8] y, bool[2,8] mask) {
        d, mask = Dropout(x)
        y = Relu(d)
    }""")
    out, recs = apply(used, RemoveIdentity())
    assert "Dropout" in op_types(out)
    assert "mask" in recs[0].stats["near_misses"][0]
    training = parse("""
    g (float[2,8] x) => (float[2,8] y) {
        t = Constant<value = bool {1}>()
        d = Dropout(x, , t)
        y = Relu(d)
    }""")
    out, recs = apply(training, RemoveIdentity())
    assert "Dropout" in op_types(out)
    assert "training_mode is True" in recs[0].stats["near_misses"][0]


def test_cast_to_same_type_removed_other_cast_kept():
    m = parse("""
    g (float[3] x) => (float[3] y, int64[3] z) {
        a = Cast<to = 1>(x)
        y = Relu(a)
        z = Cast<to = 7>(a)
    }""")
    out, recs = apply(m, RemoveIdentity())
    assert op_types(out) == ["Relu", "Cast"]
    assert recs[0].stats["rules"]["cast-noop"] == 1
    assert_equivalent(m, out)


def test_reshape_to_same_shape_removed_real_reshape_kept():
    m = parse("""
    g (float[2,3,4] x) => (float[2,3,4] y, float[6,4] z) {
        s = Constant<value = int64[3] {0, -1, 4}>()
        a = Reshape(x, s)
        y = Relu(a)
        s2 = Constant<value = int64[2] {6, 4}>()
        z = Reshape(a, s2)
    }""")
    out, recs = apply(m, RemoveIdentity())
    assert op_types(out).count("Reshape") == 1
    assert recs[0].stats["rules"]["reshape-noop"] == 1
    assert_equivalent(m, out)


def test_resolve_reshape_rules():
    assert resolve_reshape((2, 3, 4), np.array([0, -1])) == (2, 12)
    assert resolve_reshape((2, 3, 4), np.array([0, 0, 4])) == (2, 3, 4)
    assert resolve_reshape((2, 3, 4), np.array([5, -1])) is None
    assert resolve_reshape((2, 0, 4), np.array([0, 4]), allowzero=1) == (0, 4)


def test_no_change_when_nothing_matches():
    m = parse("""
    g (float[3] x) => (float[3] y) {
        y = Relu(x)
    }""")
    out, recs = apply(m, RemoveIdentity())
    assert recs[0].changes == 0
    assert_equivalent(m, out)
