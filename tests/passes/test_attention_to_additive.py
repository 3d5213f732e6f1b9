"""attention-to-additive: gating spellings matched, near misses with reasons, no product of
two activations left, the closed-form fit checked against brute force, and the reported
fit quality / fidelity recomputed from runs."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.ir.ort import run
from lsc.passes import attention_to_additive as aa
from lsc.passes.activation_stats import NormalImageSource, fit_and_holdout, tap_runs
from lsc.passes.base import PassContext, PassManager, fidelity_over

C, HW = 16, 8


def _se_model(pool="gap", gate="sigmoid", order="xg", fc=False, opset=17, gate_scale=2.5,
              extra=None, seed=0, pre="pre"):
    """x = relu(conv3x3(images)); y = conv3x3(x ⊙ gate(m)), m = pool(x); strong gate weights
    so the gate really varies from image to image."""
    rng = np.random.default_rng(seed)
    inits = {"w0": rng.normal(0, 0.5, (C, 3, 3, 3)), "b0": rng.normal(0, 0.3, C),
             "w3": rng.normal(0, 0.2, (8, C, 3, 3))}
    nodes = [helper.make_node("Conv", ["images", "w0", "b0"], ["c0"], pads=[1] * 4),
             helper.make_node("Relu", ["c0"], ["x"])]
    if pool == "gap":
        nodes.append(helper.make_node("GlobalAveragePool", ["x"], ["m"]))
    elif pool == "reducemean":
        if opset >= 18:
            inits["axes"] = np.array([-2, -1], dtype=np.int64)
            nodes.append(helper.make_node("ReduceMean", ["x", "axes"], ["m"], keepdims=1))
        else:
            nodes.append(helper.make_node("ReduceMean", ["x"], ["m"], axes=[2, 3], keepdims=1))
    elif pool == "channels":
        nodes.append(helper.make_node("ReduceMean", ["x"], ["m"], axes=[1], keepdims=1))
    if fc:
        inits.update({"g1": rng.normal(0, gate_scale / np.sqrt(C), (C, 4)), "h1": rng.normal(0, 0.1, 4),
                      "g2": rng.normal(0, gate_scale / 2, (4, C)), "h2": rng.normal(0, 0.5, C),
                      "shape": np.array([1, C, 1, 1], dtype=np.int64)})
        nodes += [helper.make_node("Flatten", ["m"], ["mf"]),
                  helper.make_node("Gemm", ["mf", "g1", "h1"], ["f1"]),
                  helper.make_node("Relu", ["f1"], ["f1r"]),
                  helper.make_node("Gemm", ["f1r", "g2", "h2"], ["f2"]),
                  helper.make_node("Reshape", ["f2", "shape"], [pre])]
    else:
        inits.update({"g1": rng.normal(0, gate_scale / np.sqrt(C), (4, C, 1, 1)), "h1": rng.normal(0, 0.1, 4),
                      "g2": rng.normal(0, gate_scale / 2, (C, 4, 1, 1)), "h2": rng.normal(0, 0.5, C)})
        nodes += [helper.make_node("Conv", ["m", "g1", "h1"], ["f1"]),
                  helper.make_node("Relu", ["f1"], ["f1r"]),
                  helper.make_node("Conv", ["f1r", "g2", "h2"], [pre])]
    if extra is not None:
        nodes += extra(inits)
    if gate == "sigmoid":
        nodes.append(helper.make_node("Sigmoid", ["pre"], ["g"]))
    elif gate == "hardsigmoid":
        nodes.append(helper.make_node("HardSigmoid", ["pre"], ["g"], alpha=1 / 6, beta=0.5))
    else:
        nodes.append(helper.make_node(gate, ["pre"], ["g"]))
    nodes.append(helper.make_node("Mul", ["x", "g"] if order == "xg" else ["g", "x"], ["se"]))
    nodes.append(helper.make_node("Conv", ["se", "w3"], ["y"], pads=[1] * 4))
    g = helper.make_graph(
        nodes, "se", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, HW, HW])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8, HW, HW])],
        [numpy_helper.from_array(np.asarray(v, dtype=v.dtype if v.dtype == np.int64 else np.float32), k)
         for k, v in inits.items()])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def _ctx(model, samples=6, **options):
    return PassContext(fidelity_source=NormalImageSource(model), fidelity_samples=samples,
                       options=options, debug=True)


def _run_pass(model, ctx):
    pm = PassManager([aa.AttentionToAdditive()])
    out = pm.run(model, ctx)
    return out, pm.records[0]


def _activation_products(model):
    """Mul nodes whose operands are both non-constant."""
    consts = {t.name for t in model.graph.initializer}
    consts |= {n.output[0] for n in model.graph.node if n.op_type == "Constant"}
    return [n.name for n in model.graph.node if n.op_type == "Mul" and all(i not in consts for i in n.input)]


def _assert_interface_kept(before, after):
    assert [(o.name, o.type.tensor_type.elem_type, [d.dim_value for d in o.type.tensor_type.shape.dim])
            for o in after.graph.output] == \
           [(o.name, o.type.tensor_type.elem_type, [d.dim_value for d in o.type.tensor_type.shape.dim])
            for o in before.graph.output]


# --------------------------------------------------------------------------- spellings

@pytest.mark.parametrize("kw", [
    dict(), dict(order="gx"), dict(gate="hardsigmoid"), dict(pool="reducemean"),
    dict(pool="reducemean", opset=18), dict(fc=True), dict(opset=21)])
def test_spellings_rewritten_to_dpu_legal_ops(kw):
    m = _se_model(**kw)
    assert _activation_products(m)
    out, rec = _run_pass(m, _ctx(m, samples=4))
    assert rec.changes == 1 and rec.stats["rewritten"] == 1
    assert not _activation_products(out)
    ops = [n.op_type for n in out.graph.node]
    assert "Sigmoid" not in ops and "HardSigmoid" not in ops and "Mul" not in ops
    assert ops.count("Resize") == 1 and ops.count("Add") == 1
    dw = next(n for n in out.graph.node if n.name.endswith("additive_scale"))
    assert dict((a.name, helper.get_attribute_value(a)) for a in dw.attribute)["group"] == C
    rs = next(n for n in out.graph.node if n.op_type == "Resize")
    scales = numpy_helper.to_array(next(t for t in out.graph.initializer if t.name == rs.input[2]))
    assert scales.tolist() == [1, 1, HW, HW]
    _assert_interface_kept(m, out)
    feed = {"images": np.random.default_rng(9).uniform(0, 1, (1, 3, HW, HW)).astype(np.float32)}
    got = run(out, feed)["y"]
    assert got.shape == (1, 8, HW, HW) and got.dtype == np.float32


def test_gate_not_ending_in_a_sigmoid_is_a_near_miss():
    m = _se_model(gate="Relu")
    out, rec = _run_pass(m, _ctx(m, samples=2))
    assert rec.changes == 0 and "not Sigmoid/HardSigmoid" in rec.stats["near_misses"][0]
    assert len(_activation_products(out)) == 1


def test_gate_reading_another_tensor_is_a_near_miss():
    """gate(GAP(x) + GAP(images')) reads more than the pooled x."""
    def extra(inits):
        inits["wz"] = np.ones((C, 3, 1, 1))
        return [helper.make_node("Conv", ["images", "wz"], ["z"]),
                helper.make_node("GlobalAveragePool", ["z"], ["mz"]),
                helper.make_node("Add", ["pre_raw", "mz"], ["pre"])]
    m = _se_model(extra=extra, pre="pre_raw")
    out, rec = _run_pass(m, _ctx(m, samples=2))
    assert rec.changes == 0
    assert "gate pools another tensor 'z'" in rec.stats["near_misses"][0]


def test_gate_with_disallowed_op_is_a_near_miss():
    m = _se_model(extra=lambda inits: [helper.make_node("Softmax", ["pre0"], ["pre"], axis=1)], pre="pre0")
    out, rec = _run_pass(m, _ctx(m, samples=2))
    assert rec.changes == 0 and "gate uses Softmax" in rec.stats["near_misses"][0]


def test_pool_over_channels_is_not_a_gate():
    m = _se_model(pool="channels")  # (only matched, never run: the gate conv wants C channels)
    blocks, misses = aa.find_blocks(m)
    assert not blocks and not misses


# --------------------------------------------------------------------------- the fit

def _sums_case(seed=1, n=5, c=7, h=4, w=3):
    rng = np.random.default_rng(seed)
    x = rng.normal(0.3, 1, (n, c, h, w))
    m = x.mean((2, 3))
    g = 1 / (1 + np.exp(-(m @ rng.normal(0, 1, (c, c)))))
    return x, m, x * g[:, :, None, None]


def test_closed_form_equals_brute_force_ridge_least_squares():
    x, m, t = _sums_case()
    n, c, h, w = x.shape
    lam = 0.37
    a, W, d = aa.solve(aa.Sums.of(x, t), lam)
    p = h * w
    for ch in range(c):
        X = np.concatenate([x[:, ch].reshape(n, -1, 1), np.repeat(m[:, None, :], p, 1),
                            np.ones((n, p, 1))], 2).reshape(n * p, c + 2)
        R = np.zeros((c + 2, c + 2))
        R[1:c + 1, 1:c + 1] = lam * np.eye(c)
        theta = np.linalg.solve(X.T @ X + R, X.T @ t[:, ch].ravel())
        np.testing.assert_allclose(theta, np.r_[a[ch], W[ch], d[ch]], rtol=1e-7, atol=1e-9)


def test_sse_and_quality_from_sums_equal_direct_computation():
    x, m, t = _sums_case(seed=2)
    s = aa.Sums.of(x, t)
    a, W, d = aa.solve(s, 0.1)
    yhat = a[None, :, None, None] * x + (m @ W.T + d)[:, :, None, None]
    np.testing.assert_allclose(aa.sse(s, a, W, d).sum(), ((yhat - t) ** 2).sum(), rtol=1e-9)
    q = aa.quality(s, a, W, d)
    sst = ((t - t.mean((0, 2, 3), keepdims=True)) ** 2).sum()
    assert q["r2"] == pytest.approx(1 - ((yhat - t) ** 2).sum() / sst, rel=1e-9)
    assert q["rel_l2"] == pytest.approx(np.linalg.norm(yhat - t) / np.linalg.norm(t), rel=1e-9)


def test_ridge_rho_by_leave_one_out_and_few_image_default():
    x, m, t = _sums_case(seed=3, n=6, c=12)
    s = aa.Sums.of(x, t)
    rho, scores = aa.choose_rho(s)
    assert rho in aa.RIDGE_GRID and scores[f"{rho:g}"] == min(scores.values())
    # the LOO score is the held-out error: recompute one fold by hand
    lam = 1.0 * aa.ridge_scale(s)
    fold = 0.0
    for j in range(6):
        keep = [k for k in range(6) if k != j]
        a, W, d = aa.solve(s.take(keep), lam)
        yhat = a[None, :, None, None] * x[j:j + 1] + (m[j:j + 1] @ W.T + d)[:, :, None, None]
        fold += ((yhat - t[j:j + 1]) ** 2).sum()
    assert scores["1"] == pytest.approx(fold, rel=1e-9)
    assert aa.choose_rho(s.take([0, 1]))[0] == 1.0


# --------------------------------------------------------------------------- reported numbers

def test_reported_fidelity_and_block_quality_are_measured():
    m = _se_model()
    ctx = _ctx(m)
    out, rec = _run_pass(m, ctx)
    s = rec.stats
    json.dumps(rec.to_json())  # report.json-ready
    split = fit_and_holdout(ctx, m)
    assert s["fit_feeds"] == 6 and s["holdout_feeds"] == 6 and s["fidelity_source"] == "context"
    for name, feeds in (("fit", split.fit), ("holdout", split.holdout)):
        direct = fidelity_over(m, out, feeds)
        assert direct["y"]["rel_l2"] == pytest.approx(s["fidelity"][name]["y"]["rel_l2"], rel=1e-9)
        # block output: original x ⊙ g vs rewritten a ⊙ x + Resize(...), by taps
        ref = np.concatenate([v["se"] for v in tap_runs(m, feeds, ["se"])])
        new = np.concatenate([v["se"] for v in tap_runs(out, feeds, ["se"])])
        (block,) = s["blocks"]
        assert block["in_context"][name]["rel_l2"] == pytest.approx(
            np.linalg.norm(new - ref) / np.linalg.norm(ref), rel=1e-6)
    (block,) = s["blocks"]
    # one block, batch fit: in-context on the fitting data is the isolated fit
    assert block["in_context"]["fit"]["r2"] == pytest.approx(block["fit"]["r2"], abs=1e-6)
    assert block["fit"]["r2"] > block["fit_scale_only"]["r2"]
    assert rec.fidelity["y"]["rel_l2"] == pytest.approx(s["fidelity"]["fit"]["y"]["rel_l2"], rel=1e-9)
    ident = fidelity_over(m, m, split.holdout)["y"]
    assert ident["cosine"] == pytest.approx(1.0, abs=1e-12) and ident["rel_l2"] == 0.0
    assert s["fidelity"]["holdout"]["y"]["cosine"] < 1.0


def _constant_gate(model, value):
    """The naive replacement: x ⊙ value (the gate replaced by a constant)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    mul = next(n for n in m.graph.node if n.op_type == "Mul")
    mul.input[1 if mul.input[0] == "x" else 0] = "half"
    m.graph.initializer.append(numpy_helper.from_array(np.array(value, dtype=np.float32), "half"))
    return m


def test_fitted_projection_beats_naive_replacement_on_held_out():
    m = _se_model(gate_scale=4.0)
    ctx = _ctx(m)
    out, rec = _run_pass(m, ctx)
    holdout = fit_and_holdout(ctx, m).holdout
    naive = fidelity_over(m, _constant_gate(m, 0.5), holdout)["y"]["rel_l2"]
    fitted = rec.stats["fidelity"]["holdout"]["y"]["rel_l2"]
    assert fitted < naive / 5
    # and the m-dependent term helps beyond a per-channel scale
    (block,) = rec.stats["blocks"]
    assert block["fit"]["rel_l2"] < block["fit_scale_only"]["rel_l2"]


@pytest.mark.parametrize("mode", ["batch", "sequential"])
def test_two_chained_blocks_both_modes(mode):
    """Two SE blocks in a row: both rewritten, levels 0/1 in sequential mode."""
    m = _se_model()
    g = m.graph
    y = next(n for n in g.node if n.output[0] == "y")
    g.node.remove(y)
    rng = np.random.default_rng(4)
    for k, v in {"q1": rng.normal(0, 1, (4, C, 1, 1)), "q2": rng.normal(0, 1, (C, 4, 1, 1))}.items():
        g.initializer.append(numpy_helper.from_array(v.astype(np.float32), k))
    g.node.extend([helper.make_node("GlobalAveragePool", ["se"], ["m2"]),
                   helper.make_node("Conv", ["m2", "q1"], ["u1"]), helper.make_node("Relu", ["u1"], ["u2"]),
                   helper.make_node("Conv", ["u2", "q2"], ["u3"]), helper.make_node("Sigmoid", ["u3"], ["u4"]),
                   helper.make_node("Mul", ["u4", "se"], ["se2"]), y])
    y.input[0] = "se2"
    onnx.checker.check_model(m)
    out, rec = _run_pass(m, _ctx(m, samples=4, attention_fit_mode=mode))
    assert rec.changes == 2 and not _activation_products(out)
    assert [b["level"] for b in rec.stats["blocks"]] == ([0, 1] if mode == "sequential" else [0, 0])
    assert rec.stats["fidelity"]["holdout"]["y"]["cosine"] > 0.99


def test_no_fidelity_source_uses_documented_fallback():
    m = _se_model()
    out, rec = _run_pass(m, PassContext(fidelity_samples=3))
    assert rec.changes == 1
    assert rec.stats["fidelity_source"].startswith("normal(0.5, 0.25) clipped to [0, 1], seed 0")
    assert rec.stats["fit_feeds"] == 3 and rec.stats["holdout_feeds"] == 3
    assert rec.fidelity is None  # the manager measures only with a source; the pass did


def test_bad_mode_and_input_untouched():
    from lsc.errors import LscInputError
    m = _se_model()
    before = m.SerializeToString()
    with pytest.raises(LscInputError, match="attention_fit_mode"):
        _run_pass(m, _ctx(m, attention_fit_mode="nope"))
    _run_pass(m, _ctx(m, samples=2))
    assert m.SerializeToString() == before


# --------------------------------------------------------------------------- exported models

def _preserved(model):
    from lsc.passes.base import build_pipeline
    from lsc.passes.pipeline import PRESERVING_PASSES

    return PassManager(build_pipeline(PRESERVING_PASSES)).run(model, PassContext())


def test_tiny_yolov8_seg_se_blocks(tmp_path):
    from lsc.compiler.importer import import_model
    from lsc.models.export import export_yolov8_seg

    export_yolov8_seg(tmp_path / "se.onnx", "n", imgsz=64, nc=2, width=0.0625, attention="se", seed=0)
    m = _preserved(import_model(tmp_path / "se.onnx", {}).model)
    assert len(aa.find_blocks(m)[0]) == 4
    muls = [n.op_type for n in m.graph.node].count("Mul")
    out, rec = _run_pass(m, _ctx(m, samples=4))
    assert rec.changes == 4 and not aa.find_blocks(out)[0]
    assert [n.op_type for n in out.graph.node].count("Mul") == muls - 4
    _assert_interface_kept(m, out)
    for b in rec.stats["blocks"]:
        assert b["in_context"]["holdout"]["r2"] > 0.99
    for name in ("output0", "output1"):
        assert rec.stats["fidelity"]["holdout"][name]["cosine"] > 0.999


def test_mobilenetv3_opset11_hardsigmoid_se(tmp_path):
    from lsc.compiler.importer import import_model
    from lsc.models.export import export_mobilenetv3

    export_mobilenetv3(tmp_path / "mnv3.onnx", imgsz=64, opset=11, scale=0.5)
    imported = import_model(tmp_path / "mnv3.onnx", {})
    assert imported.source_opset == 11 and imported.opset == 17
    m = _preserved(imported.model)
    blocks = aa.find_blocks(m)[0]
    assert len(blocks) == 9 and {b.gate_nodes[0].op_type for b in blocks} == {"HardSigmoid"}
    out, rec = _run_pass(m, _ctx(m, samples=4))
    assert rec.changes == 9 and not _activation_products(out)
    assert "HardSigmoid" not in [n.op_type for n in out.graph.node]
    _assert_interface_kept(m, out)
    assert rec.stats["fidelity"]["holdout"]["maps"]["cosine"] > 0.999


# --------------------------------------------------------------------------- feeds helper

def test_normal_source_is_deterministic_and_prefix_stable():
    m = _se_model()
    src = NormalImageSource(m, seed=0)
    a = list(src.feeds(3))
    b = list(src.feeds(5))
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa["images"], fb["images"])
    x = np.concatenate([f["images"] for f in b])
    assert x.shape == (5, 3, HW, HW) and x.dtype == np.float32 and x.min() >= 0 and x.max() <= 1
    assert abs(x.mean() - 0.5) < 0.02 and not np.array_equal(b[0]["images"], b[1]["images"])
    split = fit_and_holdout(PassContext(fidelity_samples=2), m)
    assert len(split.fit) == 2 and len(split.holdout) == 2
    np.testing.assert_array_equal(split.holdout[0]["images"], b[2]["images"])


def test_normal_source_needs_static_float_inputs():
    from lsc.errors import LscInputError
    m = _se_model()
    m.graph.input[0].type.tensor_type.shape.dim[2].dim_param = "H"
    with pytest.raises(LscInputError, match="no static shape"):
        NormalImageSource(m)


def test_short_source_gives_no_holdout():
    m = _se_model()

    class Two:
        def feeds(self, limit=None):
            yield from list(NormalImageSource(m).feeds(2))[:limit]

    out, rec = _run_pass(m, PassContext(fidelity_source=Two(), fidelity_samples=2))
    assert rec.stats["holdout_feeds"] == 0 and "holdout" not in rec.stats["fidelity"]
    assert "holdout" not in rec.stats["blocks"][0]["in_context"]


def test_fit_images_option():
    from lsc.errors import LscInputError
    m = _se_model()
    out, rec = _run_pass(m, _ctx(m, samples=2, attention_fit_images=5))
    assert rec.stats["fit_feeds"] == 5 and rec.stats["holdout_feeds"] == 5
    assert rec.stats["blocks"][0]["images"] == 5
    with pytest.raises(LscInputError, match="attention_fit_images"):
        _run_pass(m, _ctx(m, attention_fit_images=0))
