"""The DPU's activation position rules (lsc.backends.dpu.position_rules) are one fact: the
lowering checks them and the quantizer's positions satisfy them (QuantScheme.act_rules).

A Conv → HardSwish whose accumulator position ``wpos + ipos`` is negative while its output
position is too (large inputs and weights, a small output: the two input channels nearly
cancel) has ``o + min(4, shift_cut) < 0``: before the rules were declared, the lowering
refused it with an internal error ("hardswish needs output position + guard bits >= 0").
A Conv → HardSwish whose output exceeds 127·2^4 needs an output position below −4."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.cli import main

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _model(w: np.ndarray, act: str = "HardSwish") -> onnx.ModelProto:
    oc, ic = w.shape[:2]
    nodes = [helper.make_node("Conv", ["x", "w", "b"], ["c"], name="conv"),
             helper.make_node(act, ["c"], ["y"], name="act")]
    inits = [numpy_helper.from_array(w.astype(np.float32), "w"),
             numpy_helper.from_array(np.zeros(oc, np.float32), "b")]
    g = helper.make_graph(nodes, "hs", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, ic, 6, 6])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, oc, 6, 6])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def _calib(n: int = 8) -> np.ndarray:
    """Channel 0 in [0, 400), channel 1 = channel 0 plus up to ±3 (inputs at position −2)."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 400, (n, 1, 6, 6))
    return np.concatenate([a, a + rng.uniform(-3, 3, a.shape)], axis=1).astype(np.float32)


CANCEL = np.array([[100.0, -100.0], [-100.0, 100.0]]).reshape(2, 2, 1, 1)   # output ±300
LARGE = np.array([[10.0, 10.0], [-10.0, 10.0]]).reshape(2, 2, 1, 1)          # output up to 8000


@pytest.mark.parametrize("w,which", [(CANCEL, "accumulator"), (LARGE, "activation rule")])
def test_positions_satisfy_the_hard_swish_rule_and_the_binary_is_bit_exact(tmp_path, capsys, w, which):
    model, calib, out = tmp_path / "hs.onnx", tmp_path / "calib.npz", tmp_path / "hs.lsc"
    onnx.save(_model(w), str(model))
    np.savez(calib, x=_calib())
    assert main(["compile", str(model), "-o", str(out), "--calib", str(calib), "--calib-size", "4",
                 "--calib-method", "random", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    q = rep["quantization"]
    o = q["fix_pos"]["y"]
    acc = q["fix_pos"]["x"] + q["fix_pos"]["w"]
    assert -4 <= o <= 31 and acc >= 0
    assert any(which in a for a in q["adjustments"])        # the rule moved a position
    assert rep["backends"]["dpu"]["subgraphs"][0]["device"] == "DPU"
    assert main(["diff", str(out), "-n", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bit_exact"]


@pytest.mark.parametrize("w", [CANCEL, LARGE])
def test_without_the_rules_the_lowering_refuses_these_positions(w):
    """The models above do reach the limit: the positions the quantizer picks without the
    backend's rules are ones the lowering rejects with an internal error (what issue 12
    saw on YOLO11n-seg); with them, the DPU-exact rewrite lowers every layer."""
    from lsc.backends import registry
    from lsc.calib import qdq
    from lsc.calib.observers import AbsHistogram
    from lsc.errors import LscInternalError
    from lsc.ir.ort import make_session, with_outputs
    from lsc.passes.partition import partition

    dpu = registry.get("dpu")
    scheme = dpu.quant_scheme(None)
    m = _model(w)
    part = partition(m, dpu.oracle(None))
    plan = qdq.plan(m, {"conv", "act"})
    sess = make_session(with_outputs(m, plan.observed))
    hists = {t: AbsHistogram(2048) for t in plan.observed}
    for x in _calib()[:4]:
        for t, v in zip(plan.observed, sess.run(plan.observed, {"x": x[None]})):
            hists[t].update(v)
    plain = qdq.resolve_positions(plan, m, hists, "minmse")
    assert qdq.violations(plan, m, plain, scheme.act_rules)
    with pytest.raises(LscInternalError, match="hardswish needs"):
        scheme.finalize(qdq.build(m, plan, plain)[0], partition=part)
    ruled = qdq.resolve_positions(plan, m, hists, "minmse", scheme.act_rules)
    assert qdq.violations(plan, m, ruled, scheme.act_rules) == []
    scheme.finalize(qdq.build(m, plan, ruled)[0], partition=part)


def _chain_model() -> onnx.ModelProto:
    """Conv(Concat(HardSwish(conv(x)), (p + q) + v)) with p, q, v linear 1x1 convs of a large x: the
    Concat group holds a HardSwish output (position ≥ −4) and the outputs of two chained Adds
    whose inputs want position −6."""
    rng = np.random.default_rng(1)
    eye = np.eye(4, dtype=np.float32).reshape(4, 4, 1, 1)
    inits = [numpy_helper.from_array(a.astype(np.float32), n) for a, n in
             ((eye, "wp"), (eye * 0.9, "wq"), (eye * 0.8, "wv"),
              (rng.normal(0, 0.004, (4, 4, 1, 1)), "wh"), (rng.normal(0, 0.01, (4, 8, 1, 1)), "wo"))]
    conv = lambda w, y: helper.make_node("Conv", ["x", w], [y], name=y)  # noqa: E731
    nodes = [conv("wp", "p"), conv("wq", "q"), conv("wv", "v"), conv("wh", "hc"),
             helper.make_node("HardSwish", ["hc"], ["h"], name="h"),
             helper.make_node("Add", ["p", "q"], ["u"], name="u"),
             helper.make_node("Add", ["u", "v"], ["s"], name="s"),
             helper.make_node("Concat", ["h", "s"], ["cat"], name="cat", axis=1),
             helper.make_node("Conv", ["cat", "wo"], ["y"], name="head")]
    g = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 6, 6])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 6, 6])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def test_a_bounded_concat_group_propagates_its_bound_through_chained_adds(tmp_path, capsys):
    """The Adds' alignment may not coarsen the Concat group below the HardSwish bound, so it
    makes their inputs finer and passes the bound upstream (the first Add's inputs too);
    before that the two Adds undid each other and the compile stopped (YOLO11n-seg at 64²,
    the C2PSA residual Add)."""
    model, calib, out = tmp_path / "c.onnx", tmp_path / "calib.npz", tmp_path / "c.lsc"
    onnx.save(_chain_model(), str(model))
    np.savez(calib, x=np.random.default_rng(2).uniform(-8000, 8000, (6, 4, 6, 6)).astype(np.float32))
    assert main(["compile", str(model), "-o", str(out), "--calib", str(calib), "--calib-size", "4",
                 "--calib-method", "random", "--json"]) == 0
    fp = json.loads(capsys.readouterr().out)["quantization"]["fix_pos"]
    assert fp["cat"] == fp["s"] == fp["h"] == -4
    assert fp["u"] >= -4 and fp["v"] >= fp["s"] and fp["p"] >= fp["u"] and fp["q"] >= fp["u"]
    assert main(["diff", str(out), "-n", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bit_exact"]


def test_a_standalone_activation_input_stays_within_the_act_shift(tmp_path, capsys):
    """HardSigmoid after an Add of values near 4·10^11 (position −33): the standalone ACT
    reaches an accumulator position ≥ 0 only with shift_in ≤ 31, so the input group is
    clamped to −31 (before: "activation input shift 33 above 31" in the lowering, an internal
    error; YOLO11n-seg exported with calib_size=32 at 64² has such activations)."""
    one = np.eye(2, dtype=np.float32).reshape(2, 2, 1, 1)
    nodes = [helper.make_node("Conv", ["x", "w1"], ["c"], name="c"),
             helper.make_node("Add", ["c", "c"], ["s"], name="s"),
             helper.make_node("HardSigmoid", ["s"], ["h"], name="h", alpha=1 / 6, beta=0.5),
             helper.make_node("Conv", ["h", "w2"], ["y"], name="head")]
    inits = [numpy_helper.from_array(one, "w1"), numpy_helper.from_array(one * 0.5, "w2")]
    g = helper.make_graph(nodes, "sa", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4, 4])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 4, 4])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    model, calib, out = tmp_path / "sa.onnx", tmp_path / "calib.npz", tmp_path / "sa.lsc"
    onnx.save(m, str(model))
    np.savez(calib, x=np.random.default_rng(3).uniform(-2e11, 2e11, (6, 2, 4, 4)).astype(np.float32))
    assert main(["compile", str(model), "-o", str(out), "--calib", str(calib), "--calib-size", "4",
                 "--calib-method", "random", "--json"]) == 0
    q = json.loads(capsys.readouterr().out)["quantization"]
    assert any("activation rule" in a for a in q["adjustments"])
    assert min(v for k, v in q["fix_pos"].items() if not k.endswith("bias")) >= -31
    assert main(["diff", str(out), "-n", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bit_exact"]
