"""DPU-exit fix positions scored on the CPU region's outputs (lsc.calib.exit_positions):
class logits read by a CPU Sigmoid move to a finer position and the held-out score error
drops; every assignment keeps the backend's rules; the DPU binary is bit-exact with the
reference; a YOLO head is scored per branch and weighted by the anchors' scores; the result
is deterministic; ``--no-exit-positions`` keeps MinMSE."""

from __future__ import annotations

import json

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from lsc.calib import exit_positions, position_refine, qdq
from lsc.calib.quantize import QuantConfig, quantize
from lsc.calib.sources import ArraySource
from lsc.cli import main
from lsc.ir.ort import make_session
from lsc.tasks.yoloseg.layout import YoloLayout
from tests.calib.nets import _B, dpu_nodes, mixed_net, textured
from tests.calib.test_position_refine import _rules, minmse_positions
from tests.conftest import dpu_finalize


def logit_net(size=32, seed=2) -> onnx.ModelProto:
    """Conv+HardSwish → Conv (4 'class logits', most far below zero, like a detector's
    background anchors) → Sigmoid on the CPU. MinMSE covers the logits' whole range, so the
    scores near 0.5 that the sigmoid resolves are rounded to a coarse step."""
    b = _B(seed)
    x = b.conv("images", 3, 16, act="hardswish")
    h = b.conv(x, 16, 4, k=1, name="head", wscale=2.0)
    inits = {t.name: t for t in b.inits}
    bias = numpy_helper.to_array(inits["head.b"]).copy()
    bias[:] = [-40.0, -30.0, -2.0, 0.5]
    inits["head.b"].CopyFrom(numpy_helper.from_array(bias.astype(np.float32), "head.b"))
    b.op("Sigmoid", [h], "sig")
    b.nodes[-1].output[0] = "scores"
    return b.model([helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])],
                   [helper.make_tensor_value_info("scores", TensorProto.FLOAT, None)])


def _quantize(tmp_path, model, exits=True, nodes=None, **kw):
    p = tmp_path / "cal.npz"
    np.savez(p, images=textured(16, 32, seed=3))
    cfg = QuantConfig(size=8, method="random", eval_samples=4, bias_correction=False,
                      exit_positions=exits, act_rules=_rules(), finalize=dpu_finalize(), **kw)
    nodes = nodes if nodes is not None else {n.name for n in model.graph.node if n.op_type != "Sigmoid"}
    return quantize(model, nodes, ArraySource(p, model), cfg, log_fn=lambda _: None)


def _score_error(model, qmodel) -> float:
    """Mean absolute sigmoid-score error over 12 images never used for calibration."""
    f, q = make_session(model), make_session(qmodel)
    xs = textured(12, 32, seed=77)
    return float(np.mean([np.abs(q.run(None, {"images": x[None]})[0]
                                 - f.run(None, {"images": x[None]})[0]).mean() for x in xs]))


def test_exit_logits_move_finer_and_the_held_out_score_error_drops(tmp_path):
    m = logit_net()
    own = _quantize(tmp_path, m, exits=False)
    placed = _quantize(tmp_path, m)
    assert "exit_positions" not in own.report_sections["quantization"]
    sec = placed.report_sections["quantization"]["exit_positions"]
    assert sec["groups"] == 1 and sec["placed"] == ["head.y"] and sec["changed"] == 1
    assert sec["objective"] == "relative-l2" and sec["region_outputs"] == ["scores"]
    (c,) = sec["changes"]
    assert c["to"] > c["from"] and c["error_after"] < c["error_before"]
    assert placed.report_sections["quantization"]["fix_pos"]["head.y"] == c["to"]
    e0, e1 = _score_error(m, own.model), _score_error(m, placed.model)
    assert e1 < 0.7 * e0, (e0, e1)


def test_placed_positions_satisfy_the_rules_and_refinement_leaves_them(tmp_path):
    m = mixed_net()
    nodes = dpu_nodes(m)
    r = _quantize(tmp_path, m, nodes=nodes, refine_positions=True)
    q = r.report_sections["quantization"]
    assert q["exit_positions"]["placed"] == ["head.y"]
    assert all(c["group"] != "head.y" for c in q["position_refinement"]["changes"])
    plan = qdq.plan(m, nodes)
    feeds = [{"images": textured(1, 32, seed=s)} for s in (5, 6, 7)]
    pos = minmse_positions(m, plan, feeds)
    out, sec = exit_positions.place(m, plan, pos, "minmse", _rules(), feeds)
    assert qdq.violations(plan, m, out, _rules()) == []
    assert exit_positions.exit_tensors(m, plan) == ["head.y"] and sec["groups"] == 1


def test_dpu_graph_outputs_have_no_exit_to_place(tmp_path):
    """A model the DPU runs to its graph output: nothing is read on the CPU."""
    from tests.calib.test_position_refine import outlier_net

    r = _quantize(tmp_path, outlier_net(), nodes={n.name for n in outlier_net().graph.node})
    assert "exit_positions" not in r.report_sections["quantization"]


def _compile_logit_net(tmp_path, capsys, *flags):
    """(report, OUT_DIR) of ``lsc compile`` on logit_net with 6 of 12 calibration images."""
    model, calib, out = tmp_path / "l.onnx", tmp_path / "cal.npz", tmp_path / "l.lsc"
    onnx.save(logit_net(), str(model))
    np.savez(calib, images=textured(12, 32, seed=3))
    assert main(["compile", str(model), "-o", str(out), "--calib", str(calib), "--calib-size", "6",
                 *flags, "--json"]) == 0
    return json.loads(capsys.readouterr().out), out


def test_placed_binary_is_bit_exact(tmp_path, capsys):
    rep, out = _compile_logit_net(tmp_path, capsys, "--calib-method", "random")
    assert rep["options"]["exit_positions"] is True
    assert rep["options"]["reconstruct"] is True          # the default (DEFAULT_RECONSTRUCT)
    assert "reconstruction" in rep["quantization"]
    assert rep["quantization"]["exit_positions"]["changed"] == 1
    assert main(["diff", str(out), "-n", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bit_exact"]


def test_no_flags_turn_the_defaults_off(tmp_path, capsys):
    rep, _ = _compile_logit_net(tmp_path, capsys, "--no-exit-positions", "--no-reconstruct")
    assert rep["options"]["exit_positions"] is False and rep["options"]["reconstruct"] is False
    assert "exit_positions" not in rep["quantization"]
    assert "reconstruction" not in rep["quantization"]


def test_exit_placement_is_deterministic(tmp_path):
    a, b = _quantize(tmp_path, logit_net()), _quantize(tmp_path, logit_net())
    assert a.model.SerializeToString() == b.model.SerializeToString()
    sa, sb = (r.report_sections["quantization"]["exit_positions"] for r in (a, b))
    assert {k: v for k, v in sa.items() if k != "seconds"} == \
        {k: v for k, v in sb.items() if k != "seconds"}


def test_yolo_objective_weights_anchors_by_score_per_branch():
    """Background anchors (score ~0 in both) do not count; each branch is normalized on its
    own, so the class rows weigh as much as the pixel-sized box rows."""
    lay = YoloLayout("output0", None, 2, 0)
    ref = np.zeros((1, 1, 6, 3))
    ref[0, 0, :4] = [[100, 200, 300], [100, 200, 300], [10, 20, 30], [10, 20, 30]]
    ref[0, 0, 4:] = [[0.9, 0.0, 0.0], [0.1, 0.0, 0.0]]
    bg = ref.copy()
    bg[0, 0, :4, 1:] += 50.0                     # only background boxes move
    assert exit_positions._weighted(bg, ref, lay) == 0.0
    fg = ref.copy()
    fg[0, 0, 4, 0] = 0.8                         # the foreground score moves by 0.1
    e = exit_positions._weighted(fg, ref, lay)
    assert np.isclose(e, 0.01 / (0.81 + 0.01))   # cls rows alone, weight 0.9 cancels
    assert position_refine.rel_sq(fg, ref) < 0.1 * e   # unweighted, the boxes drown it


def test_yolo_layout_is_read_from_every_graph_output():
    """The CPU region of a YOLOv8-seg model makes output0 only (the prototypes leave the
    DPU as a graph output), yet nc is 2, not 4 + 34 rows of 'scores'."""
    A = 8 * 8 + 4 * 4 + 2 * 2
    outs = [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 38, A]),
            helper.make_tensor_value_info("output1", TensorProto.FLOAT, [1, 32, 16, 16])]
    g = helper.make_graph([], "g", [helper.make_tensor_value_info(
        "images", TensorProto.FLOAT, [1, 3, 64, 64])], outs)
    region = exit_positions._Region(None, ("x",), ("output0",))
    got = exit_positions._with_layout(helper.make_model(g), region)
    assert got.layout == YoloLayout("output0", "output1", 2, 32)
    det = exit_positions._with_layout(helper.make_model(g), exit_positions._Region(
        None, ("x",), ("output1",)))
    assert det.layout is None                      # output0 not made in the region


def test_a_cpu_node_that_feeds_the_dpu_again_is_not_a_tail():
    """conv1 → Sigmoid (CPU) → conv2 (DPU): conv1's output position also reaches the DPU
    through the Sigmoid, so it is not placed on a CPU-only objective; the model has no tail."""
    b = _B(5)
    x = b.conv("images", 3, 8, name="c1")
    s = b.op("Sigmoid", [x], "sig")
    b.conv(s, 8, 4, k=1, name="c2")
    b.nodes[-1].output[0] = "out"
    m = b.model([helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 32, 32])],
                [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])
    plan = qdq.plan(m, {"c1", "c2"})
    assert exit_positions.tail_nodes(m, plan) == []
    assert exit_positions.exit_tensors(m, plan) == []


def test_the_summary_line_names_the_exit_placement_and_the_reconstruction():
    from lsc.compiler.summary import format_quantization

    line = format_quantization({"fix_pos_method": "minmse",
                                "exit_positions": {"changed": 3, "groups": 9},
                                "reconstruction": {"kept": 29, "seconds": 58.7}})
    assert "exit positions moved 3 of 9 DPU exits" in line
    assert "weight rounding reconstructed in 29 convs (59 s)" in line
    assert "exit positions" not in format_quantization({"fix_pos_method": "minmse"})


def test_exit_placement_does_not_depend_on_the_thread_count(tmp_path):
    one = _quantize(tmp_path, mixed_net(), nodes=dpu_nodes(mixed_net()), threads=1)
    two = _quantize(tmp_path, mixed_net(), nodes=dpu_nodes(mixed_net()), threads=2)
    assert one.model.SerializeToString() == two.model.SerializeToString()
    assert one.report_sections["quantization"]["exit_positions"]["changes"] == \
        two.report_sections["quantization"]["exit_positions"]["changes"]
