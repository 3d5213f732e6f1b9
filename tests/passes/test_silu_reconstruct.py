"""silu-to-hardswish's block-wise reconstruction and its per-branch / task fidelity: the
refit lowers the held-out error against the SiLU teacher, is byte-identical run to run,
is skipped above the threshold (auto) and absent when off; the branch figures are checked
by hand."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.ir.conv_patches import onnx_layout, padded, patches, weight_layout
from lsc.ir.ort import make_session
from lsc.passes import fidelity as fd
from lsc.passes import silu_reconstruct as sr
from lsc.passes import silu_to_hardswish as sh
from lsc.passes.activation_stats import NormalImageSource, copy_model, fit_and_holdout
from lsc.passes.base import PassContext, PassManager, infer_shapes


def _run_pass(model, samples=4, source=None, **options):
    ctx = PassContext(fidelity_source=source or NormalImageSource(model), fidelity_samples=samples,
                      options=options)
    pm = PassManager([sh.SiluToHardSwish()])
    return pm.run(model, ctx), pm.records[0]


def _outputs(model, feeds):
    sess = make_session(model)
    names = [o.name for o in sess.get_outputs()]
    return [dict(zip(names, sess.run(names, f))) for f in feeds]


def _silu_chain(depth=4, ch=8, hw=24, seed=0):
    """x → depth × (3x3 Conv → SiLU) → 1x1 Conv → y: every SiLU feeds one conv."""
    rng = np.random.default_rng(seed)
    nodes, inits, prev, cin = [], {}, "x", 3
    for i in range(depth):
        inits[f"w{i}"] = rng.normal(0, 1.2 / np.sqrt(9 * cin), (ch, cin, 3, 3))
        inits[f"b{i}"] = rng.normal(0, 0.5, ch)
        nodes += [helper.make_node("Conv", [prev, f"w{i}", f"b{i}"], [f"c{i}"], f"conv{i}", pads=[1] * 4),
                  helper.make_node("Sigmoid", [f"c{i}"], [f"s{i}"], f"sigmoid{i}"),
                  helper.make_node("Mul", [f"c{i}", f"s{i}"], [f"a{i}"], f"mul{i}")]
        prev, cin = f"a{i}", ch
    inits["wo"], inits["bo"] = rng.normal(0, 0.5, (4, ch, 1, 1)), np.zeros(4)
    nodes.append(helper.make_node("Conv", [prev, "wo", "bo"], ["y"], "head"))
    g = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, hw, hw])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, hw, hw])],
                          [numpy_helper.from_array(np.asarray(v, np.float32), k) for k, v in inits.items()])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def _silu_detect(nc=2, ch=8, seed=0):
    """A YOLOv8-detect-shaped model on 64x64: a stride-8 conv, two stride-2 convs (each
    with SiLU), per level a 1x1 conv to 4 + nc rows, reshaped and concatenated into
    output0 (1, 4 + nc, 84) (the anchors of strides 8, 16, 32)."""
    rng = np.random.default_rng(seed)
    nodes, inits, prev, cin, levels = [], {}, "x", 3, []
    for i, (k, stride) in enumerate(((8, 8), (3, 2), (3, 2))):
        inits[f"w{i}"] = rng.normal(0, 1.5 / np.sqrt(k * k * cin), (ch, cin, k, k))
        inits[f"b{i}"] = rng.normal(0, 0.5, ch)
        pads = [0] * 4 if k == 8 else [1] * 4
        nodes += [helper.make_node("Conv", [prev, f"w{i}", f"b{i}"], [f"c{i}"], f"conv{i}",
                                   strides=[stride] * 2, pads=pads),
                  helper.make_node("Sigmoid", [f"c{i}"], [f"s{i}"], f"sigmoid{i}"),
                  helper.make_node("Mul", [f"c{i}", f"s{i}"], [f"a{i}"], f"mul{i}")]
        inits[f"hw{i}"], inits[f"hb{i}"] = rng.normal(0, 0.5, (4 + nc, ch, 1, 1)), rng.normal(0, 0.1, 4 + nc)
        nodes += [helper.make_node("Conv", [f"a{i}", f"hw{i}", f"hb{i}"], [f"h{i}"], f"head{i}"),
                  helper.make_node("Reshape", [f"h{i}", "shape"], [f"r{i}"], f"reshape{i}")]
        levels.append(f"r{i}")
        prev, cin = f"a{i}", ch
    nodes.append(helper.make_node("Concat", levels, ["output0"], "concat", axis=2))
    tensors = [numpy_helper.from_array(np.asarray(v, np.float32), k) for k, v in inits.items()]
    tensors.append(numpy_helper.from_array(np.array([1, 4 + nc, -1], np.int64), "shape"))
    g = helper.make_graph(nodes, "detect", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 64, 64])],
                          [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 4 + nc, 84])], tensors)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def _mean_rel_l2(ref_model, model, feeds):
    refs, news = _outputs(ref_model, feeds), _outputs(model, feeds)
    r = fd.compare(refs, news, None)["branches"]
    return float(np.mean([v["rel_l2"] for v in r.values()]))


@pytest.fixture(scope="module")
def chain():
    return _silu_chain()


@pytest.fixture(scope="module")
def chain_runs(chain):
    """The pass with the reconstruction off and on (same feeds)."""
    off, rec_off = _run_pass(chain, samples=8, silu_reconstruct="off")
    on, rec_on = _run_pass(chain, samples=8, silu_reconstruct="on")
    return off, rec_off, on, rec_on


def test_reconstruction_lowers_held_out_error_vs_mean_shift(chain, chain_runs):
    off, rec_off, on, rec_on = chain_runs
    r = rec_on.stats["reconstruction"]
    assert rec_on.stats["kept_model"] == "reconstructed" and r["kept"]
    assert set(r["convs_changed"]) <= {n.name for n in chain.graph.node if n.op_type == "Conv"}
    assert r["convs_changed"] and r["seconds"] > 0
    json.dumps(rec_on.to_json())                       # report.json-ready
    # images neither the fit nor the pass's decision saw
    unseen = list(NormalImageSource(chain, seed=5).feeds(6))
    e_off, e_on = _mean_rel_l2(chain, off, unseen), _mean_rel_l2(chain, on, unseen)
    assert e_on < 0.5 * e_off, (e_on, e_off)    # measured 0.017 vs 0.108


def test_reconstruction_is_byte_identical_run_to_run(chain, chain_runs):
    again, _ = _run_pass(chain, samples=8, silu_reconstruct="on")
    assert again.SerializeToString() == chain_runs[2].SerializeToString()


def test_off_leaves_todays_model(chain, chain_runs):
    """'off' gives exactly what the mean-shift rewrite gives (compensate on the rewrite)."""
    off, rec_off = chain_runs[0], chain_runs[1]
    created: list[str] = []
    rewritten = sh._Rules(created).run(copy_model(chain), PassContext())
    plain = infer_shapes(rewritten.model)
    ctx = PassContext(fidelity_source=NormalImageSource(chain), fidelity_samples=8)
    comp, _ = sh.compensate(chain, plain, created, fit_and_holdout(ctx, chain).fit)
    expect = comp if rec_off.stats["kept"] == "compensated" else plain
    assert rec_off.stats["reconstruction"]["decision"] == "off"
    a, b = infer_shapes(expect), off
    assert [n.SerializeToString() for n in a.graph.node] == [n.SerializeToString() for n in b.graph.node]
    assert {t.name: t.SerializeToString() for t in a.graph.initializer} == \
           {t.name: t.SerializeToString() for t in b.graph.initializer}
    assert not any("silu_recon" in t.name for t in off.graph.initializer)


@pytest.fixture(scope="module")
def tiny_yolo(tmp_path_factory):
    """The tiny SE YOLOv8-seg (64x64, SiLU) after the semantics-preserving passes."""
    from lsc.compiler.importer import import_model
    from lsc.models.export import export_yolov8_seg
    from lsc.passes.base import build_pipeline
    from lsc.passes.pipeline import PRESERVING_PASSES

    path = tmp_path_factory.mktemp("yolo") / "tiny.onnx"
    export_yolov8_seg(path, "n", imgsz=64, nc=2, width=0.0625, attention="se", seed=0)
    return PassManager(build_pipeline(PRESERVING_PASSES)).run(import_model(path, {}).model, PassContext())


def test_auto_skips_above_threshold_and_runs_below(chain):
    det = _silu_detect()
    _, rec = _run_pass(det, samples=2, silu_reconstruct_min_cosine=0.0, silu_reconstruct_min_f1=0.0)
    r = rec.stats["reconstruction"]
    assert r["mode"] == "auto" and not r["below_threshold"] and r["yolo_head"] == "detect"
    assert r["decision"] == "skipped: fidelity at or above the threshold" and "units" not in r
    assert set(rec.stats["branch_fidelity"]["plain"]) == {"output0[box]", "output0[cls]"}
    _, rec = _run_pass(det, samples=2, silu_reconstruct_min_cosine=1.5)
    r = rec.stats["reconstruction"]
    assert r["below_threshold"] and "min branch cosine" in r["why"]
    assert sorted(u["kind"] for u in r["units"]) == ["HardSwish"] * 3 + ["linear"] * 3
    # a model without YOLO head outputs: auto leaves it alone even below the threshold
    _, rec = _run_pass(chain, samples=2, silu_reconstruct_min_cosine=1.5)
    r = rec.stats["reconstruction"]
    assert r["below_threshold"] and r["decision"].startswith("skipped: no YOLO head") and "units" not in r


def test_bad_mode_is_an_input_error(chain):
    from lsc.errors import LscInputError

    with pytest.raises(LscInputError, match="silu_reconstruct"):
        _run_pass(chain, silu_reconstruct="maybe")
    with pytest.raises(LscInputError, match="silu_reconstruct_rho"):
        _run_pass(chain, silu_reconstruct="on", silu_reconstruct_rho="x")


# --------------------------------------------------------------------------- fidelity


def _detect_outputs(nc=2, hw=(64, 64), seed=0):
    from lsc.tasks.yoloseg import anchor_count

    a = anchor_count(hw)
    rng = np.random.default_rng(seed)
    o0 = np.zeros((1, 4 + nc, a), np.float32)
    o0[0, 0:2] = rng.uniform(8, 56, (2, a))
    o0[0, 2:4] = rng.uniform(4, 12, (2, a))
    o0[0, 4:] = rng.uniform(0, 0.1, (nc, a))
    o0[0, 4, 3], o0[0, 5, 40] = 0.9, 0.8          # two confident detections
    o0[0, 0:4, 3], o0[0, 0:4, 40] = [16, 16, 10, 10], [44, 44, 12, 12]
    return {"output0": o0}


def test_detect_layout_branches_and_f1_by_hand():
    ref = _detect_outputs()
    lay = fd.yolo_layout(ref, (64, 64))
    assert lay == fd.YoloLayout("output0", None, 2, 0) and lay.task == "detect"
    assert fd.yolo_layout(ref, (96, 96)) is None          # anchors do not fit that input
    new = {"output0": ref["output0"].copy()}
    new["output0"][0, 4:] *= 2.0                           # class scores doubled, boxes the same
    new["output0"][0, 5, 40] = 0.1                         # the second detection lost
    res = fd.compare([ref], [new], (64, 64))
    br = res["branches"]
    assert set(br) == {"output0[box]", "output0[cls]"}
    assert br["output0[box]"]["cosine"] == pytest.approx(1.0) and br["output0[box]"]["rel_l2"] == 0.0
    r, c = ref["output0"][0, 4:].astype(np.float64).ravel(), new["output0"][0, 4:].astype(np.float64).ravel()
    assert br["output0[cls]"]["cosine"] == pytest.approx(r @ c / np.linalg.norm(r) / np.linalg.norm(c))
    assert br["output0[cls]"]["rel_l2"] == pytest.approx(np.linalg.norm(c - r) / np.linalg.norm(r))
    t = res["task"]
    assert (t["detections_original"], t["detections_replaced"], t["matched"]) == (2, 1, 1)
    assert t["agreement_f1"] == pytest.approx(2 * 1 / 3) and t["mean_mask_iou"] is None


def test_segment_layout_keeps_the_four_branches():
    from lsc.tasks.yoloseg import anchor_count

    a = anchor_count((64, 64))
    out = {"output0": np.zeros((1, 4 + 2 + 32, a), np.float32), "output1": np.zeros((1, 32, 16, 16), np.float32)}
    lay = fd.yolo_layout(out, (64, 64))
    assert lay == fd.YoloLayout("output0", "output1", 2, 32)
    assert set(fd.branches(out, lay)) == {"output0[box]", "output0[cls]", "output0[mask_coef]", "output1[proto]"}


def test_pass_reports_branches_and_task_on_a_tiny_yolo(tiny_yolo):
    m = tiny_yolo
    out, rec = _run_pass(m, samples=2, silu_reconstruct="off")
    s = rec.stats
    keys = {"output0[box]", "output0[cls]", "output0[mask_coef]", "output1[proto]"}
    assert set(s["branch_fidelity"]["plain"]) == keys
    assert isinstance(s["task"]["plain"], dict) and "agreement_f1" in s["task"]["plain"]
    assert s["fidelity_line"].startswith("holdout feeds: ")
    # the kept candidate's branch figure equals one recomputed from runs on the held-out feeds
    ctx = PassContext(fidelity_source=NormalImageSource(m), fidelity_samples=2)
    held = fit_and_holdout(ctx, m).holdout
    direct = fd.compare(_outputs(m, held), _outputs(out, held), (64, 64))["branches"]
    kept = s["kept_model"]
    for k in keys:
        assert s["branch_fidelity"][kept][k]["cosine"] == pytest.approx(direct[k]["cosine"], rel=1e-9)


def test_units_and_patches_match_the_convolution(chain):
    """The im2col at sampled positions reproduces ORT's conv output there."""
    created: list[str] = []
    plain = infer_shapes(sh._Rules(created).run(copy_model(chain), PassContext()).model)
    units, skipped = sr.find_units(plain, created)
    assert [u.act for u in units] == ["HardSwish"] * 4 + [None] and not skipped
    feed = next(NormalImageSource(chain).feeds(1))
    sess = make_session(__import__("lsc.ir.ort", fromlist=["with_outputs"]).with_outputs(plain, ["a0", "c1"]))
    a0, c1 = sess.run(["a0", "c1"], feed)
    u = units[1]
    flat = np.array([0, 5, 100, 24 * 24 - 1])
    p = patches(padded(a0, u.geo), u.geo, flat, 24)
    w = numpy_helper.to_array(next(t for t in plain.graph.initializer if t.name == u.weight))
    b = numpy_helper.to_array(next(t for t in plain.graph.initializer if t.name == u.bias))
    z = np.matmul(p, weight_layout(w, u.geo).transpose(0, 2, 1))[0] + b
    np.testing.assert_allclose(z, c1[0].reshape(8, -1)[:, flat].T, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(onnx_layout(weight_layout(w, u.geo), u.geo, w.shape[1]), w)


def test_compile_option_is_validated_and_reaches_the_pass():
    from pathlib import Path

    from lsc.compiler.config import CompileOptions
    from lsc.compiler.driver import _options_json
    from lsc.errors import LscInputError

    with pytest.raises(LscInputError, match="--silu-reconstruct"):
        CompileOptions(model=Path("m.onnx"), silu_reconstruct="maybe").validate()
    opts = CompileOptions(model=Path("m.onnx"), silu_reconstruct="off")
    assert _options_json(opts, [], type("Q", (), {"method": "x", "size": 1})(), "dpu", None)[
        "silu_reconstruct"] == "off"


def test_selective_update_rules_on_branch_error_cosine_and_a_large_f1_drop():
    def rep(rel, cos, f1):
        return {"branches": {"box": {"cosine": 0.999, "rel_l2": 0.05},
                             "cls": {"cosine": cos, "rel_l2": rel}},
                "task": {"agreement_f1": f1} if f1 is not None else None}
    cur = rep(0.40, 0.90, 0.80)
    assert sh.improves(rep(0.30, 0.95, 0.78), cur)[0]           # small F1 noise: not ruled on
    assert sh.improves(rep(0.30, 0.95, None), cur)[0]           # no task figure
    ok, why = sh.improves(rep(0.30, 0.95, 0.80 - sh.F1_DROP_LIMIT - 0.01), cur)
    assert not ok and "detection F1 fell" in why
    assert sh.improves(rep(0.45, 0.95, 0.90), cur) == (False, "no lower mean branch rel-L2")
    assert sh.improves(rep(0.30, 0.85, 0.90), cur) == (False, "lower min branch cosine")
