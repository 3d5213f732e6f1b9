"""The segmented statistics pass (ObserverChain) observes exactly what one session does."""

import numpy as np
import onnx
import pytest

from lsc.calib import observer_chain, qdq, quantize as qz
from lsc.calib.quantize import ObserverChain, QuantConfig, _statistics, observer_session, quantize
from lsc.calib.sources import ArraySource
from tests.calib.nets import dpu_nodes, mixed_net, relu_chain, textured


def _plan(model):
    model = onnx.shape_inference.infer_shapes(model)
    return model, qdq.plan(model, dpu_nodes(model))


def _names(plan):
    return list(dict.fromkeys(plan.observed + [c.qpoint for c in plan.convs]))


def _source(tmp_path, model, n=5, seed=9):
    p = tmp_path / "cal.npz"
    np.savez(p, images=textured(n, 32, seed=seed))
    return ArraySource(p, model)


@pytest.mark.parametrize("net", [mixed_net, relu_chain])
@pytest.mark.parametrize("budget", [1, 20000])
def test_chain_yields_every_tap_once_bit_identical_to_one_session(net, budget):
    model, plan = _plan(net())
    names = _names(plan)
    chain = ObserverChain(model, names, threads=1, budget=budget)
    assert len(chain.segments) > 1
    feed = {"images": textured(1, 32, seed=5)}
    keep = feed["images"].copy()
    want = dict(zip(names, observer_session(model, names, 1).run(names, feed)))
    seen = {}
    for taps, shared in chain.stream(feed):
        assert set(shared) <= set(taps)
        for t, x in taps.items():
            assert t not in seen
            seen[t] = x.copy()
            if t not in shared:
                x[...] = -1.0               # the caller may scribble on unshared taps
    assert set(seen) == set(names)
    for t in names:
        assert seen[t].dtype == want[t].dtype and np.array_equal(seen[t], want[t]), t
    assert np.array_equal(feed["images"], keep)


def test_chain_is_one_session_when_taps_fit_or_sizes_are_unknown():
    model, plan = _plan(mixed_net())
    assert len(ObserverChain(model, _names(plan), 1).segments) == 1
    bare = onnx.ModelProto()
    bare.CopyFrom(model)
    del bare.graph.value_info[:]                     # no tap sizes: cannot budget
    chain = ObserverChain(bare, _names(plan), 1, budget=1)
    assert len(chain.segments) == 1
    feed = {"images": textured(1, 32, seed=2)}
    (taps, shared), = list(chain.stream(feed))
    assert set(taps) == set(_names(plan)) and shared == {"images"}


def test_observer_session_does_not_keep_the_serialized_model():
    model, plan = _plan(relu_chain())
    sess = observer_session(model, plan.observed, 1)
    assert getattr(sess, "_model_bytes", None) is None
    assert sess.run(plan.observed[:1], {"images": textured(1, 32)})[0].shape == (1, 3, 32, 32)


@pytest.mark.parametrize("method", ["random", "avis"])
def test_statistics_and_quantized_model_identical_with_segments(tmp_path, monkeypatch, method):
    model, plan = _plan(mixed_net())
    src = _source(tmp_path, model)
    picked = list(range(len(src)))
    cfg = QuantConfig(bins=256, method=method)
    h1, m1, s1 = _statistics(model, plan, src, picked, cfg)
    qcfg = QuantConfig(size=4, method=method, eval_samples=1)
    base = quantize(model, dpu_nodes(model), src, qcfg)
    monkeypatch.setattr(observer_chain, "SEGMENT_TAP_BYTES", 1)
    assert len(ObserverChain(model, _names(plan), 1).segments) > 1
    h2, m2, s2 = _statistics(model, plan, src, picked, cfg)
    assert set(h1) == set(h2) and set(m1) == set(m2)
    for t in h1:
        a, b = h1[t], h2[t]
        assert (a.exp, a.amax, a.count, a.zeros) == (b.exp, b.amax, b.count, b.zeros), t
        assert np.array_equal(a.counts, b.counts), t
    assert all(np.array_equal(m1[t], m2[t]) for t in m1)
    assert s1 == s2 and (method != "random" or len(s1) == len(picked))
    seg = quantize(model, dpu_nodes(model), src, qcfg)
    assert seg.model.SerializeToString() == base.model.SerializeToString()
    fix = [r.report_sections["quantization"]["fix_pos"] for r in (seg, base)]
    assert fix[0] == fix[1]


def _with_weight_inputs(model):
    """IR-3 style: every initializer also listed as a graph input."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    m.ir_version = 3
    for t in m.graph.initializer:
        m.graph.input.append(onnx.helper.make_tensor_value_info(t.name, t.data_type, t.dims))
    return m


def _reshape_net():
    """A weight of 4096 floats, a Reshape by an int64 initializer and a float Resize scale:
    shape inference reads the last two by value."""
    rng = np.random.default_rng(4)
    h = onnx.helper
    inits = [onnx.numpy_helper.from_array(rng.standard_normal((64, 64)).astype(np.float32), "w"),
             onnx.numpy_helper.from_array(np.array([1, 1, 64, 64], np.int64), "shape"),
             onnx.numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), "scales")]
    nodes = [h.make_node("MatMul", ["x", "w"], ["mm"]),
             h.make_node("Reshape", ["mm", "shape"], ["r"]),
             h.make_node("Resize", ["r", "", "scales"], ["y"], mode="nearest")]
    g = h.make_graph(nodes, "g", [h.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [64, 64])],
                     [h.make_tensor_value_info("y", onnx.TensorProto.FLOAT, None)], inits)
    return h.make_model(g, opset_imports=[h.make_opsetid("", 17)])


@pytest.mark.parametrize("make", [mixed_net, relu_chain, _reshape_net,
                                  lambda: _with_weight_inputs(mixed_net())])
def test_light_shape_inference_equals_onnx(make):
    model = make()
    del model.graph.value_info[:]
    for o in model.graph.output:
        o.ClearField("type")
    want = onnx.shape_inference.infer_shapes(model).SerializeToString()
    mine = onnx.ModelProto()
    mine.CopyFrom(model)
    assert qz._infer_shapes(mine).SerializeToString() == want
    assert len(mine.graph.value_info) > 0


def test_activation_positions_match_the_blas_dot_formulation():
    """The MinMSE error is now summed by numpy's pairwise reduction instead of np.dot: the
    same positions on a spread of distributions (the errors differ only in the last bits)."""
    from lsc.calib import fixpos
    from lsc.calib.observers import AbsHistogram

    def dot_pos(h):
        pts, wts = h.support()
        pts = pts.astype(np.float32)
        p0 = fixpos.nonoverflow_pos(h.amax)

        def err(p):
            q = np.minimum(np.floor(pts * np.float32(2.0 ** p) + np.float32(0.5)), np.float32(127))
            q = q * np.float32(2.0 ** -p) - pts
            return float(np.dot(wts, q * q))
        best, best_err = p0, err(p0)
        for p in range(p0 + 1, p0 + 1 + fixpos.MINMSE_EXTRA):
            if err(p) < best_err:
                best, best_err = p, err(p)
        return best

    rng = np.random.default_rng(12)
    picked = set()
    for i in range(60):
        n = int(rng.integers(100, 20000))
        kind = i % 4
        x = {0: rng.standard_normal(n), 1: rng.laplace(0, 1, n), 2: rng.uniform(0, 1, n),
             3: np.concatenate([rng.standard_normal(n) * 0.05, [rng.uniform(1, 50)]])}[kind]
        h = AbsHistogram(2048)
        h.update((x * np.exp(rng.uniform(-6, 6))).astype(np.float32))
        p = fixpos.activation_pos(h)
        assert p == dot_pos(h)
        picked.add(p - fixpos.nonoverflow_pos(h.amax))
    assert len(picked) > 1                  # both clipping and non-clipping choices occur
