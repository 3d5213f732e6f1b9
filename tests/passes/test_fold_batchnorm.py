"""fold-batchnorm: Conv/ConvTranspose + BN → conv with folded weights."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from equivalence import apply, assert_equivalent, op_types
from lsc.passes.fold_batchnorm import FoldBatchNorm, fold_bn_into_weights


def conv_bn_model(op: str = "Conv", group: int = 1, bias: bool = True, extra_reader=False,
                  bn_is_output=True, opset: int = 17, eps: float = 1e-3) -> onnx.ModelProto:
    rng = np.random.default_rng(3)
    cin, cout = 4, 6
    if op == "Conv":
        w = rng.normal(0, 0.5, (cout, cin // group, 3, 3)).astype(np.float32)
    else:
        w = rng.normal(0, 0.5, (cin, cout // group, 3, 3)).astype(np.float32)
    inits = [numpy_helper.from_array(w, "w"),
             numpy_helper.from_array(rng.uniform(0.5, 2, cout).astype(np.float32), "gamma"),
             numpy_helper.from_array(rng.normal(0, 1, cout).astype(np.float32), "beta"),
             numpy_helper.from_array(rng.normal(0, 1, cout).astype(np.float32), "mean"),
             numpy_helper.from_array(rng.uniform(0.1, 3, cout).astype(np.float32), "var")]
    conv_in = ["x", "w"]
    if bias:
        inits.append(numpy_helper.from_array(rng.normal(0, 1, cout).astype(np.float32), "b"))
        conv_in.append("b")
    kw = {"pads": [1, 1, 1, 1], "group": group}
    if op == "ConvTranspose":
        kw["strides"] = [2, 2]
    nodes = [helper.make_node(op, conv_in, ["c"], name="conv", **kw),
             helper.make_node("BatchNormalization", ["c", "gamma", "beta", "mean", "var"],
                              ["bn"], name="bn", epsilon=eps)]
    outputs = []
    if bn_is_output:
        outputs.append(helper.make_tensor_value_info("bn", TensorProto.FLOAT, None))
    else:
        nodes.append(helper.make_node("Relu", ["bn"], ["y"]))
        outputs.append(helper.make_tensor_value_info("y", TensorProto.FLOAT, None))
    if extra_reader:
        nodes.append(helper.make_node("Sigmoid", ["c"], ["side"]))
        outputs.append(helper.make_tensor_value_info("side", TensorProto.FLOAT, None))
    g = helper.make_graph(nodes, "convbn",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, cin, 8, 8])],
                          outputs, inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)], ir_version=8)


@pytest.mark.parametrize("op,group,bias", [("Conv", 1, True), ("Conv", 2, False),
                                           ("ConvTranspose", 1, True), ("ConvTranspose", 2, False)])
def test_conv_bn_folded_and_equivalent(op, group, bias):
    m = conv_bn_model(op, group, bias)
    out, recs = apply(m, FoldBatchNorm())
    assert op_types(out) == [op]
    assert out.graph.node[0].output[0] == "bn"  # the graph output keeps its name
    assert recs[0].stats["rules"]["conv-bn"] == 1
    assert {t.name for t in out.graph.initializer}.isdisjoint({"gamma", "beta", "mean", "var"})
    assert_equivalent(m, out)


@pytest.mark.parametrize("opset", [17, 21])
def test_folded_inside_graph_across_opsets(opset):
    m = conv_bn_model(bn_is_output=False, opset=opset)
    out, _ = apply(m, FoldBatchNorm())
    assert op_types(out) == ["Conv", "Relu"]
    assert_equivalent(m, out)


def test_shared_conv_output_not_folded():
    m = conv_bn_model(extra_reader=True)
    out, recs = apply(m, FoldBatchNorm())
    assert "BatchNormalization" in op_types(out)
    assert "other consumers" in recs[0].stats["near_misses"][0]
    assert_equivalent(m, out)


def test_standalone_bn_stays():
    m = conv_bn_model(bn_is_output=False)
    g = m.graph
    g.node[0].op_type = "Relu"
    del g.node[0].input[1:]
    del g.node[0].attribute[:]
    g.input[0].type.tensor_type.shape.dim[1].dim_value = 6
    out, recs = apply(m, FoldBatchNorm())
    assert "BatchNormalization" in op_types(out)
    assert "standalone" in recs[0].stats["near_misses"][0]


def test_shared_weight_between_two_convs_kept_for_the_other():
    m = conv_bn_model(bn_is_output=False)
    m.graph.node.append(helper.make_node("Conv", ["x", "w"], ["c2"], pads=[1, 1, 1, 1]))
    m.graph.output.append(helper.make_tensor_value_info("c2", TensorProto.FLOAT, None))
    out, _ = apply(m, FoldBatchNorm())
    assert "BatchNormalization" not in op_types(out)
    assert "w" in {t.name for t in out.graph.initializer}
    assert_equivalent(m, out)


def test_math_matches_formula():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(3, 2, 1, 1))
    b, g, beta, mu, var = (rng.uniform(0.5, 1.5, 3) for _ in range(5))
    w2, b2 = fold_bn_into_weights("Conv", w, b, 1, g, beta, mu, var, 1e-5)
    f = g / np.sqrt(var + 1e-5)
    np.testing.assert_allclose(w2[:, 0, 0, 0], w[:, 0, 0, 0] * f)
    np.testing.assert_allclose(b2, (b - mu) * f + beta)
