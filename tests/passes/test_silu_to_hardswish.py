"""silu-to-hardswish: every spelling matched, near misses kept with reasons, the reported
fidelity recomputed from runs, and the mean-shift compensation measured to help."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.ir.ort import run
from lsc.passes import silu_to_hardswish as sh
from lsc.passes.activation_stats import NormalImageSource, channel_means, fit_and_holdout
from lsc.passes.base import PassContext, PassManager, fidelity_over

RNG_SEED = 0


def _model(nodes, inits, in_shape=(1, 3, 12, 12), outputs=None, opset=17):
    outputs = outputs or {"y": [1, 3, 12, 12]}
    g = helper.make_graph(
        nodes, "t", [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(in_shape))],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs.items()],
        [numpy_helper.from_array(np.asarray(v, dtype=np.float32), k) for k, v in inits.items()])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def _feed(shape=(1, 3, 12, 12), seed=1):
    return {"x": np.random.default_rng(seed).normal(0, 2, shape).astype(np.float32)}


def _ctx(model=None, samples=4, **options):
    # these tests are about the mean-shift compensation: the reconstruction
    # (tests/passes/test_silu_reconstruct.py) stays off unless a test asks for it
    options.setdefault("silu_reconstruct", "off")
    src = NormalImageSource(model) if model is not None else None
    return PassContext(fidelity_source=src, fidelity_samples=samples, options=options, debug=True)


def _silu_then_conv(pad=1, seed=RNG_SEED, order="xs"):
    rng = np.random.default_rng(seed)
    inits = {"w1": rng.normal(0, 0.6, (8, 3, 3, 3)), "b1": rng.normal(0, 0.6, 8),
             "w2": rng.normal(0, 0.3, (6, 8, 3, 3)), "b2": rng.normal(0, 0.1, 6)}
    mul_in = ["c1", "s1"] if order == "xs" else ["s1", "c1"]
    nodes = [helper.make_node("Conv", ["x", "w1", "b1"], ["c1"], pads=[1] * 4),
             helper.make_node("Sigmoid", ["c1"], ["s1"]),
             helper.make_node("Mul", mul_in, ["a1"]),
             helper.make_node("Conv", ["a1", "w2", "b2"], ["y"], pads=[pad] * 4)]
    return _model(nodes, inits, outputs={"y": [1, 6, 12, 12]})


def _silu_pairs(model):
    """(Mul, Sigmoid) pairs spelling x*sigmoid(x) that remain."""
    prod = {o: n for n in model.graph.node for o in n.output}
    pairs = []
    for n in model.graph.node:
        if n.op_type == "Mul":
            for i in (0, 1):
                s = prod.get(n.input[1 - i])
                if s is not None and s.op_type == "Sigmoid" and s.input[0] == n.input[i]:
                    pairs.append((n.name, s.name))
    return pairs


def _ops(model):
    return [n.op_type for n in model.graph.node]


def _run_pass(model, ctx):
    pm = PassManager([sh.SiluToHardSwish()])
    out = pm.run(model, ctx)
    return out, pm.records[0]


# --------------------------------------------------------------------------- spellings

@pytest.mark.parametrize("order", ["xs", "sx"])
def test_mul_sigmoid_both_orders_become_hardswish(order):
    m = _silu_then_conv(order=order)
    out, rec = _run_pass(m, PassContext())
    assert rec.stats["rules"]["mul-sigmoid"] == 1 and rec.stats["replaced"] == 1
    assert _ops(out) == ["Conv", "HardSwish", "Conv"]
    assert not _silu_pairs(out)
    assert [o.name for o in out.graph.output] == ["y"]


def test_replacement_computes_hardswish_exactly():
    nodes = [helper.make_node("Sigmoid", ["x"], ["s"]), helper.make_node("Mul", ["x", "s"], ["y"])]
    m = _model(nodes, {}, outputs={"y": [1, 3, 12, 12]})
    out, _ = _run_pass(m, PassContext())
    feed = _feed()
    got = run(out, feed)["y"]
    assert got.shape == (1, 3, 12, 12) and got.dtype == np.float32
    np.testing.assert_allclose(got, sh.hardswish(feed["x"]), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(run(m, feed)["y"], sh.silu(feed["x"]), rtol=1e-4, atol=1e-5)


def test_beta_one_spelling_matched_and_its_mul_removed():
    nodes = [helper.make_node("Mul", ["x", "one"], ["bx"]), helper.make_node("Sigmoid", ["bx"], ["s"]),
             helper.make_node("Mul", ["s", "x"], ["y"])]
    m = _model(nodes, {"one": np.array(1.0)}, outputs={"y": [1, 3, 12, 12]})
    out, rec = _run_pass(m, PassContext())
    assert _ops(out) == ["HardSwish"] and rec.stats["replaced"] == 1


def test_beta_not_one_is_a_near_miss():
    nodes = [helper.make_node("Mul", ["x", "beta"], ["bx"]), helper.make_node("Sigmoid", ["bx"], ["s"]),
             helper.make_node("Mul", ["x", "s"], ["y"])]
    m = _model(nodes, {"beta": np.array(1.702)}, outputs={"y": [1, 3, 12, 12]})
    out, rec = _run_pass(m, PassContext(debug=True))
    assert rec.changes == 0 and _ops(out) == ["Mul", "Sigmoid", "Mul"]
    (reason,) = rec.stats["near_misses"]["mul-sigmoid"]
    assert "beta=1.702" in reason


def test_shared_sigmoid_is_a_near_miss():
    nodes = [helper.make_node("Sigmoid", ["x"], ["s"]), helper.make_node("Mul", ["x", "s"], ["y"]),
             helper.make_node("Add", ["s", "y"], ["z"])]
    m = _model(nodes, {}, outputs={"z": [1, 3, 12, 12]})
    out, rec = _run_pass(m, PassContext(debug=True))
    assert rec.changes == 0 and "Sigmoid" in _ops(out)
    assert "another consumer" in rec.stats["near_misses"]["mul-sigmoid"][0]


def test_sigmoid_that_is_a_graph_output_is_a_near_miss():
    nodes = [helper.make_node("Sigmoid", ["x"], ["s"]), helper.make_node("Mul", ["x", "s"], ["y"])]
    m = _model(nodes, {}, outputs={"y": [1, 3, 12, 12], "s": [1, 3, 12, 12]})
    out, rec = _run_pass(m, PassContext(debug=True))
    assert rec.changes == 0 and "graph output" in rec.stats["near_misses"]["mul-sigmoid"][0]


def test_gating_mul_is_not_touched():
    """x * sigmoid(conv(x)) is a gate, not SiLU: no rewrite, no near miss."""
    rng = np.random.default_rng(0)
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"]), helper.make_node("Sigmoid", ["c"], ["s"]),
             helper.make_node("Mul", ["x", "s"], ["y"])]
    m = _model(nodes, {"w": rng.normal(0, 1, (3, 3, 1, 1))}, outputs={"y": [1, 3, 12, 12]})
    out, rec = _run_pass(m, PassContext(debug=True))
    assert rec.changes == 0 and not rec.stats["near_misses"]


@pytest.mark.parametrize("op,domain", [("Swish", "com.example"), ("SiLU", "custom"), ("Silu", "ai.vendor")])
def test_swish_named_ops_any_domain(op, domain):
    node = helper.make_node(op, ["x"], ["y"], domain=domain)
    g = helper.make_graph([node], "t", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 4])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 4, 4])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid(domain, 1)])
    m.ir_version = 8
    out, rec = _run_pass(m, PassContext())
    assert rec.stats["rules"]["swish-op"] == 1 and _ops(out) == ["HardSwish"]
    assert out.graph.node[0].domain == ""
    feed = _feed((1, 3, 4, 4))
    np.testing.assert_allclose(run(out, feed)["y"], sh.hardswish(feed["x"]), rtol=1e-4, atol=1e-5)


def test_swish_with_alpha_not_one_is_a_near_miss():
    node = helper.make_node("Swish", ["x"], ["y"], domain="com.example", alpha=1.5)
    g = helper.make_graph([node], "t", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 4])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 4, 4])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.example", 1)])
    _, rec = _run_pass(m, PassContext(debug=True))
    assert rec.changes == 0 and "alpha=1.5" in rec.stats["near_misses"]["swish-op"][0]


def test_requires_opset_14():
    m = _silu_then_conv()
    m.opset_import[0].version = 13
    assert "opset" in sh.SiluToHardSwish().requires(m)


# --------------------------------------------------------------------------- compensation

def test_conv_bias_delta_is_exact_on_interior_pixels():
    """Conv(x + δ) − Conv(x) equals Δb away from the padded border (grouped conv too)."""
    rng = np.random.default_rng(3)
    for group in (1, 2, 8):
        w = rng.normal(0, 1, (8, 8 // group, 3, 3)).astype(np.float32)
        nodes = [helper.make_node("Conv", ["x", "w"], ["y"], pads=[1] * 4, group=group)]
        m = _model(nodes, {"w": w}, in_shape=(1, 8, 7, 7), outputs={"y": [1, 8, 7, 7]})
        delta = rng.normal(0, 1, 8)
        x = rng.normal(0, 1, (1, 8, 7, 7)).astype(np.float32)
        shifted = (x + delta[None, :, None, None]).astype(np.float32)
        diff = run(m, {"x": shifted})["y"].astype(np.float64) - run(m, {"x": x})["y"]
        expect = sh.conv_bias_delta(w, group, delta)
        np.testing.assert_allclose(diff[0, :, 1:-1, 1:-1], np.broadcast_to(expect[:, None, None], (8, 5, 5)),
                                   rtol=1e-4, atol=1e-4)
        assert not np.allclose(diff[0, :, 0, 0], expect, atol=1e-3)  # the border is not exact


def test_compensation_improves_fidelity_and_reported_fidelity_is_real():
    m = _silu_then_conv()
    ctx = _ctx(m)
    out, rec = _run_pass(m, ctx)
    s = rec.stats
    json.dumps(rec.to_json())  # report.json-ready
    assert s["compensated_convs"] == 1 and s["compensated_activations"] == 1
    assert s["kept"] == "compensated"
    for split in ("fit", "holdout"):
        assert s["fidelity_compensated"][split]["y"]["rel_l2"] < s["fidelity_uncompensated"][split]["y"]["rel_l2"]
    # the numbers are recomputed from runs
    feeds = fit_and_holdout(ctx, m)
    direct = fidelity_over(m, out, feeds.fit)
    assert direct["y"]["rel_l2"] == pytest.approx(s["fidelity_compensated"]["fit"]["y"]["rel_l2"], rel=1e-9)
    assert rec.fidelity["y"]["rel_l2"] == pytest.approx(direct["y"]["rel_l2"], rel=1e-9)
    plain, _ = _run_pass(m, PassContext())
    assert fidelity_over(m, plain, feeds.holdout)["y"]["cosine"] == pytest.approx(
        s["fidelity_uncompensated"]["holdout"]["y"]["cosine"], rel=1e-12)
    # skipping the pass: identity fidelity; after it: below 1
    ident = fidelity_over(m, m, feeds.fit)["y"]
    assert ident["cosine"] == pytest.approx(1.0, abs=1e-12) and ident["rel_l2"] == 0.0
    assert 0 < direct["y"]["rel_l2"] and direct["y"]["cosine"] < 1.0


def test_compensation_disabled_by_option():
    m = _silu_then_conv()
    out, rec = _run_pass(m, _ctx(m, silu_compensation=False))
    assert rec.stats["compensation"] == "off" and rec.stats["compensated_convs"] == 0
    b2 = next(t for t in out.graph.initializer if t.name == "b2")
    np.testing.assert_array_equal(numpy_helper.to_array(b2),
                                  numpy_helper.to_array(next(t for t in m.graph.initializer if t.name == "b2")))
    assert "fidelity_uncompensated" in rec.stats and "fidelity_compensated" not in rec.stats


def test_no_fidelity_source_means_no_compensation_by_default():
    m = _silu_then_conv()
    out, rec = _run_pass(m, PassContext())
    assert rec.stats["compensation"] == "off" and rec.fidelity is None


def test_forced_compensation_without_source_uses_documented_fallback():
    m = _silu_then_conv()
    _, rec = _run_pass(m, PassContext(options={"silu_compensation": True}))
    assert rec.stats["fidelity_source"].startswith("normal(0.5, 0.25)")
    assert rec.stats["compensated_convs"] == 1


def _split_concat_model():
    """silu → Split(3, 5) → [Conv1x1 → y0, Concat(part1, z) → Resize×2 → Conv1x1 → y1]."""
    rng = np.random.default_rng(5)
    inits = {"w1": rng.normal(0, 0.7, (8, 3, 1, 1)), "b1": rng.normal(0, 0.5, 8),
             "wz": rng.normal(0, 0.7, (2, 3, 1, 1)), "split": np.array([3, 5]),
             "w2": rng.normal(0, 0.5, (4, 3, 1, 1)), "w3": rng.normal(0, 0.5, (4, 7, 1, 1)),
             "b3": rng.normal(0, 0.1, 4), "sc": np.array([1, 1, 2, 2])}
    nodes = [helper.make_node("Conv", ["x", "w1", "b1"], ["c1"]),
             helper.make_node("Sigmoid", ["c1"], ["s1"]), helper.make_node("Mul", ["c1", "s1"], ["a1"]),
             helper.make_node("Conv", ["x", "wz"], ["z"]),
             helper.make_node("Split", ["a1", "split"], ["p0", "p1"], axis=1),
             helper.make_node("Conv", ["p0", "w2"], ["y0"]),
             helper.make_node("Concat", ["p1", "z"], ["cat"], axis=1),
             helper.make_node("Resize", ["cat", "", "sc"], ["up"], mode="nearest"),
             helper.make_node("Conv", ["up", "w3", "b3"], ["y1"])]
    inits["split"] = inits["split"].astype(np.int64)
    g = helper.make_graph(nodes, "t", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 6, 6])],
                          [helper.make_tensor_value_info("y0", TensorProto.FLOAT, [1, 4, 6, 6]),
                           helper.make_tensor_value_info("y1", TensorProto.FLOAT, [1, 4, 12, 12])],
                          [numpy_helper.from_array(np.asarray(v, dtype=np.int64 if k == "split" else np.float32), k)
                           for k, v in inits.items()])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


@pytest.mark.parametrize("mode", ["batch", "sequential"])
def test_shift_reaches_convs_through_split_concat_resize_and_matches_means(mode):
    """With 1x1 convs the correction is exact in the mean: E[y] of the compensated model
    equals E[y] of the SiLU model on the fitting feeds."""
    m = _split_concat_model()
    ctx = _ctx(m, silu_compensation_mode=mode)
    out, rec = _run_pass(m, ctx)
    assert rec.stats["compensated_convs"] == 2 and rec.stats["kept"] == "compensated"
    fit = fit_and_holdout(ctx, m).fit
    ref = channel_means(m, fit, ["y0", "y1"])
    got = channel_means(out, fit, ["y0", "y1"])
    plain, _ = _run_pass(m, PassContext())
    raw = channel_means(plain, fit, ["y0", "y1"])
    for k in ("y0", "y1"):
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-4, atol=1e-5)
        assert np.abs(raw[k] - ref[k]).max() > 1e-3


def test_shift_sinks_reasons():
    nodes = [helper.make_node("Sigmoid", ["x"], ["s"]), helper.make_node("Mul", ["x", "s"], ["a"]),
             helper.make_node("Sigmoid", ["a"], ["y"])]
    m = _model(nodes, {}, outputs={"y": [1, 3, 12, 12]})
    out, rec = _run_pass(m, _ctx(m))
    assert rec.stats["compensated_convs"] == 0 and rec.stats["compensation"] == "not applicable"
    assert "not shift-transparent" in rec.stats["uncompensated_reasons"][0]


def _chain(depth=5, seed=7):
    rng = np.random.default_rng(seed)
    nodes, inits, prev, c = [], {}, "x", 3
    for i in range(depth):
        inits[f"w{i}"] = rng.normal(0, 1.2 / np.sqrt(9 * c), (8, c, 3, 3))
        inits[f"b{i}"] = rng.normal(0, 0.8, 8)
        nodes += [helper.make_node("Conv", [prev, f"w{i}", f"b{i}"], [f"c{i}"], pads=[1] * 4),
                  helper.make_node("Sigmoid", [f"c{i}"], [f"s{i}"]),
                  helper.make_node("Mul", [f"c{i}", f"s{i}"], [f"a{i}"])]
        prev, c = f"a{i}", 8
    inits["wo"] = rng.normal(0, 0.3, (4, 8, 3, 3))
    nodes.append(helper.make_node("Conv", [prev, "wo"], ["y"], pads=[1] * 4))
    return _model(nodes, inits, in_shape=(1, 3, 16, 16), outputs={"y": [1, 4, 16, 16]})


def test_sequential_and_batch_both_help_on_a_chain():
    m = _chain()
    for mode in ("batch", "sequential"):
        out, rec = _run_pass(m, _ctx(m, silu_compensation_mode=mode))
        s = rec.stats
        assert s["replaced"] == 5 and s["compensated_convs"] == 5 and not _silu_pairs(out)
        assert s["levels"] == (1 if mode == "batch" else 5)
        for split in ("fit", "holdout"):
            assert (s["fidelity_compensated"][split]["y"]["rel_l2"]
                    < s["fidelity_uncompensated"][split]["y"]["rel_l2"])


def test_bad_mode_is_an_input_error():
    from lsc.errors import LscInputError
    m = _silu_then_conv()
    with pytest.raises(LscInputError, match="silu_compensation_mode"):
        _run_pass(m, _ctx(m, silu_compensation_mode="nope"))


def test_input_model_is_not_modified():
    m = _silu_then_conv()
    before = m.SerializeToString()
    _run_pass(m, _ctx(m))
    assert m.SerializeToString() == before


# --------------------------------------------------------------------------- exported model

@pytest.fixture(scope="module")
def tiny_yolo_se(tmp_path_factory):
    """The tiny SE YOLOv8-seg (64x64) after the semantics-preserving passes."""
    from lsc.compiler.importer import import_model
    from lsc.models.export import export_yolov8_seg
    from lsc.passes.base import build_pipeline
    from lsc.passes.pipeline import PRESERVING_PASSES

    path = tmp_path_factory.mktemp("yolo") / "tiny_se.onnx"
    export_yolov8_seg(path, "n", imgsz=64, nc=2, width=0.0625, attention="se", seed=0)
    model = import_model(path, {}).model
    return PassManager(build_pipeline(PRESERVING_PASSES)).run(model, PassContext())


def test_tiny_yolov8_seg_all_silu_replaced_and_compensation_helps(tiny_yolo_se):
    m = tiny_yolo_se
    n_silu = len(_silu_pairs(m))
    assert n_silu > 50
    out, rec = _run_pass(m, _ctx(m, samples=4))
    s = rec.stats
    assert s["replaced"] == n_silu and not _silu_pairs(out)
    assert [n.op_type for n in out.graph.node].count("HardSwish") == n_silu
    # the SE gates' Sigmoids stay (they gate, they are not SiLU)
    assert [n.op_type for n in out.graph.node].count("Sigmoid") == 4 + 1
    before = {o.name: [d.dim_value for d in o.type.tensor_type.shape.dim] for o in m.graph.output}
    after = {o.name: [d.dim_value for d in o.type.tensor_type.shape.dim] for o in out.graph.output}
    assert before == after == {"output0": [1, 38, 84], "output1": [1, 32, 16, 16]}
    assert s["compensated_convs"] > 40 and s["kept"] == "compensated"
    for name in ("output0", "output1"):
        assert (s["fidelity_compensated"]["fit"][name]["rel_l2"]
                < s["fidelity_uncompensated"]["fit"][name]["rel_l2"])
    assert s["fidelity_compensated"]["holdout"]["output0"]["cosine"] > 0.999


def test_compensation_that_does_not_help_is_rejected(monkeypatch):
    """The pass keeps whichever model measures better: a compensation made worse on
    purpose (every sink bias pushed by +5) is measured and dropped."""
    real = sh.compensate

    def worse(reference, plain, acts, feeds, mode="batch", **kw):
        model, info = real(reference, plain, acts, feeds, mode, **kw)
        for t in model.graph.initializer:
            if t.name.endswith("_bias_silu_comp"):
                t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(t) + 5.0, t.name))
        return model, info

    monkeypatch.setattr(sh, "compensate", worse)
    m = _silu_then_conv()
    out, rec = _run_pass(m, _ctx(m))
    s = rec.stats
    assert s["kept"] == "uncompensated" and s["compensation"] == "rejected (no fidelity gain)"
    assert s["compensated_convs"] == 0 and s["compensable_convs"] == 1
    assert (s["fidelity_compensated"]["fit"]["y"]["rel_l2"]
            > s["fidelity_uncompensated"]["fit"]["y"]["rel_l2"])
    plain, _ = _run_pass(m, PassContext())
    assert out.SerializeToString() == plain.SerializeToString()


def test_auto_mode_keeps_the_best_of_batch_and_sequential():
    m = _chain(depth=4, seed=11)
    out, rec = _run_pass(m, _ctx(m, silu_compensation_mode="auto"))
    s = rec.stats
    by = s["fidelity_by_mode"]
    assert set(by) == {"batch", "sequential"}
    best = min(by, key=lambda k: by[k]["fit"]["y"]["rel_l2"])
    assert s["compensation"] == best and s["fidelity_compensated"] == by[best]
    assert s["levels"] == (1 if best == "batch" else 4)
    assert rec.fidelity["y"]["rel_l2"] == pytest.approx(by[best]["fit"]["y"]["rel_l2"], rel=1e-9)
