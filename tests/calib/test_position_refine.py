"""Output-aware fix positions (lsc.calib.position_refine): they lower the held-out output
error where MinMSE is suboptimal, every refined assignment satisfies the backend's rules
(the DPU binary lowers and is bit-exact with the reference), and the result is
deterministic."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.calib import position_refine, qdq
from lsc.calib.quantize import QuantConfig, quantize
from lsc.calib.sources import ArraySource
from lsc.cli import main
from lsc.errors import LscInputError
from lsc.ir.ort import make_session
from tests.calib.nets import _B, dpu_nodes, mixed_net, textured
from tests.conftest import dpu_finalize


def outlier_net(size=32, seed=4, gain=16.0, damp=8.0) -> onnx.ModelProto:
    """Conv+HardSwish → Conv+ReLU → Conv. Two of the first conv's 16 channels are ``gain``×
    larger and the second conv reads them ``gain · damp``× weaker (same float function up to
    the 1/damp): MinMSE on the first activation keeps the two outliers unclipped at the cost
    of the other 14 channels' resolution, though the next conv hardly sees the outliers.
    HardSwish is not positively homogeneous, so equalization cannot undo it."""
    b = _B(seed)
    x = b.conv("images", 3, 16, act="hardswish")
    x = b.conv(x, 16, 8, act="relu")
    b.conv(x, 8, 4, k=1)
    b.nodes[-1].output[0] = "out"
    inits = {t.name: t for t in b.inits}
    w1, b1, w2 = (numpy_helper.to_array(inits[n]).copy() for n in ("conv1.w", "conv1.b", "conv2.w"))
    w1[:2] *= gain
    b1[:2] *= gain
    w2[:, :2] /= gain * damp
    for n, a in (("conv1.w", w1), ("conv1.b", b1), ("conv2.w", w2)):
        inits[n].CopyFrom(numpy_helper.from_array(a, n))
    return b.model([helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])],
                   [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])


def _rules():
    from lsc.backends import registry

    return registry.get("dpu").quant_scheme(None).act_rules


def minmse_positions(model, plan, feeds) -> qdq.Positions:
    """MinMSE positions of ``plan`` from |x| histograms of ``model`` on ``feeds``, with the
    DPU's activation rules (what the quantizer places before any refinement)."""
    from lsc.calib.observers import AbsHistogram
    from lsc.ir.ort import with_outputs

    sess = make_session(with_outputs(model, plan.observed))
    hists = {t: AbsHistogram(2048) for t in plan.observed}
    for f in feeds:
        for t, v in zip(plan.observed, sess.run(plan.observed, f)):
            hists[t].update(v)
    return qdq.resolve_positions(plan, model, hists, "minmse", _rules())


def _quantize(tmp_path, model, refine, nodes=None, **kw):
    p = tmp_path / "cal.npz"
    np.savez(p, images=textured(16, 32, seed=3))
    cfg = QuantConfig(size=8, method="random", eval_samples=4, bias_correction=False,
                      refine_positions=refine, act_rules=_rules(), finalize=dpu_finalize(), **kw)
    nodes = nodes if nodes is not None else {n.name for n in model.graph.node}
    return quantize(model, nodes, ArraySource(p, model), cfg, log_fn=lambda _: None)


def _held_out_error(model, qmodel) -> float:
    """Mean relative L2 of the output over 12 images never used for calibration."""
    f, q = make_session(model), make_session(qmodel)
    errs = []
    for x in textured(12, 32, seed=77):
        ref = f.run(None, {"images": x[None]})[0]
        errs.append(np.linalg.norm(q.run(None, {"images": x[None]})[0] - ref) / np.linalg.norm(ref))
    return float(np.mean(errs))


def test_refinement_lowers_held_out_output_error_where_minmse_is_suboptimal(tmp_path):
    m = outlier_net()
    plain = _quantize(tmp_path, m, False)
    refined = _quantize(tmp_path, m, True)
    sec = refined.report_sections["quantization"]["position_refinement"]
    assert sec["changed"] >= 1 and not sec["reverted"]
    assert sec["block_error_after"] < sec["block_error_before"]
    assert sec["output_error_after"] < sec["output_error_before"]
    moved = {c["group"]: (c["from"], c["to"]) for c in sec["changes"]}
    assert moved["conv1.a"][1] == moved["conv1.a"][0] + 1        # finer: the outliers clip
    e0, e1 = _held_out_error(m, plain.model), _held_out_error(m, refined.model)
    assert e1 < 0.9 * e0, (e0, e1)


def test_refined_positions_satisfy_the_rules_and_a_blocked_move_is_not_taken(tmp_path):
    """mixed_net (Add alignment, Concat and MaxPool groups, a HardSwish) and a HardSwish
    conv whose output sits on the rule's bound −4: every refined assignment passes
    ``qdq.violations``; the move below the bound is counted as blocked."""
    from tests.calib.test_act_position_rules import LARGE, _calib, _model

    m = mixed_net()
    r = _quantize(tmp_path, m, True, nodes=dpu_nodes(m))
    sec = r.report_sections["quantization"]["position_refinement"]
    assert sec["tried"] == sec["groups"] and sec["blocked_candidates"] >= 1
    hs = _model(LARGE)
    p = tmp_path / "x.npz"
    np.savez(p, x=_calib())
    res = quantize(hs, {"conv", "act"}, ArraySource(p, hs),
                   QuantConfig(size=4, method="random", eval_samples=2, refine_positions=True,
                               act_rules=_rules(), finalize=dpu_finalize()),
                   log_fn=lambda _: None)
    q = res.report_sections["quantization"]
    assert q["fix_pos"]["y"] == -4 and q["position_refinement"]["blocked_candidates"] >= 1
    for model, nodes in ((m, dpu_nodes(m)), (outlier_net(), None)):
        plan = qdq.plan(model, nodes or {n.name for n in model.graph.node})
        rng = np.random.default_rng(0)
        feeds = [{"images": textured(1, 32, seed=int(s))} for s in rng.integers(0, 99, 3)]
        pos = minmse_positions(model, plan, feeds)
        out, _ = position_refine.refine(model, plan, pos, "minmse", _rules(), feeds)
        assert qdq.violations(plan, model, out, _rules()) == []


def test_refined_binary_lowers_and_is_bit_exact(tmp_path, capsys):
    model, calib, out = tmp_path / "o.onnx", tmp_path / "cal.npz", tmp_path / "o.lsc"
    onnx.save(outlier_net(), str(model))
    np.savez(calib, images=textured(12, 32, seed=3))
    assert main(["compile", str(model), "-o", str(out), "--calib", str(calib), "--calib-size", "6",
                 "--calib-method", "random", "--refine-positions", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["options"]["refine_positions"] is True
    assert rep["quantization"]["position_refinement"]["changed"] >= 1
    assert [s["device"] for s in rep["backends"]["dpu"]["subgraphs"]] == ["DPU"]
    assert main(["diff", str(out), "-n", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bit_exact"]


def test_refinement_is_deterministic(tmp_path):
    m = outlier_net()
    a = _quantize(tmp_path, m, True)
    b = _quantize(tmp_path, m, True)
    assert a.model.SerializeToString() == b.model.SerializeToString()
    sa, sb = (r.report_sections["quantization"]["position_refinement"] for r in (a, b))
    assert {k: v for k, v in sa.items() if k != "seconds"} == \
        {k: v for k, v in sb.items() if k != "seconds"}


def test_rounds_are_bounded():
    m = outlier_net()
    plan = qdq.plan(m, {n.name for n in m.graph.node})
    with pytest.raises(LscInputError, match="rounds"):
        position_refine.refine(m, plan, None, "minmse", {}, [],
                               position_refine.RefineConfig(rounds=position_refine.MAX_ROUNDS + 1))
