"""The DPU's eltwise-multiply and position-field rules are satisfied by the quantizer
(QuantScheme.act_rules "Mul" and ANY_TENSOR, lsc.backends.dpu.position_rules), and a float
model whose activations overflow gets a one-line error, not an internal one.

A Mul of relu(50·(x0 − x1)) and relu(−50·(x0 − x1) + 0.01) is near zero everywhere, so
MinMSE gives its output a fine position: the product shift ``apos + bpos − opos`` falls below
the eltwise engine's −7 (isa.ELEW_SHIFT_OUT), which the lowering refused with an internal
error (issue 12's tiny YOLO11n-seg)."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.cli import main

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _mul_model(scale: float = 50.0) -> onnx.ModelProto:
    w1 = np.array([[1.0, -1.0], [0.5, 0.5]], np.float32).reshape(2, 2, 1, 1) * scale
    nodes = [helper.make_node("Conv", ["x", "w1", "b1"], ["c1"], name="conv1"),
             helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
             helper.make_node("Conv", ["x", "w2", "b2"], ["c2"], name="conv2"),
             helper.make_node("Relu", ["c2"], ["r2"], name="relu2"),
             helper.make_node("Mul", ["r1", "r2"], ["p"], name="mul"),
             helper.make_node("Conv", ["p", "w3", "b1"], ["y"], name="conv3")]
    inits = [numpy_helper.from_array(w1, "w1"),
             numpy_helper.from_array(np.zeros(2, np.float32), "b1"),
             numpy_helper.from_array(-w1, "w2"),
             numpy_helper.from_array(np.full(2, 0.01, np.float32), "b2"),
             numpy_helper.from_array(np.eye(2, dtype=np.float32).reshape(2, 2, 1, 1), "w3")]
    g = helper.make_graph(nodes, "mul", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 6, 6])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 6, 6])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def _compile(tmp_path, model, capsys, method="random"):
    path, calib, out = tmp_path / "m.onnx", tmp_path / "calib.npz", tmp_path / "m.lsc"
    onnx.save(model, str(path))
    np.savez(calib, x=np.random.default_rng(0).uniform(-4, 4, (8, 2, 6, 6)).astype(np.float32))
    rc = main(["compile", str(path), "-o", str(out), "--calib", str(calib), "--calib-size", "4",
               "--calib-method", method, "--json"])
    return rc, out, capsys.readouterr()


def test_product_shift_is_satisfied_and_the_binary_is_bit_exact(tmp_path, capsys):
    rc, out, cap = _compile(tmp_path, _mul_model(), capsys)
    assert rc == 0, cap.err
    rep = json.loads(cap.out)
    fp = rep["quantization"]["fix_pos"]
    shift = fp["r1"] + fp["r2"] - fp["p"]
    assert -7 <= shift <= 25
    assert any("product shift" in a for a in rep["quantization"]["adjustments"])
    assert [s["device"] for s in rep["backends"]["dpu"]["subgraphs"]] == ["DPU"]
    assert main(["diff", str(out), "-n", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bit_exact"]


def test_without_the_mul_rule_the_positions_break_the_eltwise_range():
    """The rule is what moves the position: the positions resolved without it break the
    eltwise range, those resolved with the DPU's full rule set break nothing."""
    from lsc.backends import registry
    from lsc.calib import qdq
    from lsc.calib.observers import AbsHistogram
    from lsc.ir.ort import make_session, with_outputs

    rules = registry.get("dpu").quant_scheme(None).act_rules
    m = _mul_model()
    plan = qdq.plan(m, {n.name for n in m.graph.node})
    sess = make_session(with_outputs(m, plan.observed))
    hists = {t: AbsHistogram(2048) for t in plan.observed}
    for x in np.random.default_rng(0).uniform(-4, 4, (4, 1, 2, 6, 6)).astype(np.float32):
        for t, v in zip(plan.observed, sess.run(plan.observed, {"x": x})):
            hists[t].update(v)
    without = {k: v for k, v in rules.items() if k != "Mul"}
    plain = qdq.resolve_positions(plan, m, hists, "minmse", without)
    assert any("product shift" in b for b in qdq.violations(plan, m, plain, rules))
    ruled = qdq.resolve_positions(plan, m, hists, "minmse", rules)
    assert qdq.violations(plan, m, ruled, rules) == []


@pytest.mark.parametrize("method", ["kcenter", "random"])   # selection scores; statistics pass
def test_overflowing_activations_are_a_one_line_input_error(tmp_path, capsys, method):
    rc, out, cap = _compile(tmp_path, _mul_model(scale=1e19), capsys, method=method)
    assert rc == 2
    assert "activations overflow" in cap.err and "Traceback" not in cap.err
    assert not out.exists()
