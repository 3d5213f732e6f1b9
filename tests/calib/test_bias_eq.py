"""Bias correction and cross-layer equalization: measured INT8-vs-FP32 error on held-out
inputs (figures printed with -s), the equivalence of equalization, and its safe paths."""

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from lsc.calib import bias_correction, equalization
from lsc.calib.quantize import QuantConfig, quantize
from lsc.calib.sources import ArraySource
from lsc.ir.ort import make_session
from tests.calib.nets import _B, dpu_nodes, mixed_net, relu_chain, textured


def _held_out_error(fmodel, qmodel, x):
    f, q = make_session(fmodel), make_session(qmodel)
    errs = []
    for i in range(len(x)):
        for a, b in zip(f.run(None, {"images": x[i:i + 1]}), q.run(None, {"images": x[i:i + 1]})):
            errs.append(np.linalg.norm(b - a) / np.linalg.norm(a))
    return float(np.mean(errs))


def _quant(m, path, **kw):
    cfg = QuantConfig(size=16, method="random", eval_samples=2, **kw)
    return quantize(m, dpu_nodes(m), ArraySource(path, m), cfg)


@pytest.mark.parametrize("net", ["mixed", "relu_chain"])
def test_bias_correction_reduces_held_out_error(tmp_path, net):
    m = mixed_net() if net == "mixed" else relu_chain(uneven=False)
    p = tmp_path / "cal.npz"
    np.savez(p, images=textured(24, seed=0))
    held = textured(16, seed=7)
    off = _quant(m, p, bias_correction=False, equalization="off")
    on = _quant(m, p, bias_correction=True, equalization="off")
    e_off, e_on = _held_out_error(m, off.model, held), _held_out_error(m, on.model, held)
    print(f"\n{net}: held-out mean rel. L2 error INT8 vs FP32: no BC {e_off:.5f}, BC {e_on:.5f}")
    assert e_on < 0.97 * e_off
    layers = on.report_sections["quantization"]["bias_correction"]["layers"]
    assert all(v["residual_max"] < v["max_abs_shift"] + 1e-9 for v in layers.values())


def test_equalization_is_exact_and_reduces_error(tmp_path):
    m = relu_chain(uneven=True)
    eq, stats = equalization.equalize(m)
    assert stats["pairs"] == [["conv1", "conv2"], ["conv2", "conv3"]]
    assert max(stats["range_spread_after"]) < min(stats["range_spread_before"])
    x = textured(4, seed=3)
    a, b = make_session(m), make_session(eq)
    for i in range(4):
        for ra, rb in zip(a.run(None, {"images": x[i:i + 1]}), b.run(None, {"images": x[i:i + 1]})):
            assert ra.shape == rb.shape and ra.dtype == rb.dtype
            np.testing.assert_allclose(rb, ra, rtol=1e-4, atol=1e-5)
    p = tmp_path / "cal.npz"
    np.savez(p, images=textured(24, seed=0))
    held = textured(16, seed=7)
    off = _quant(m, p, bias_correction=False, equalization="off")
    auto = _quant(m, p, bias_correction=False, equalization="auto")
    e_off, e_on = _held_out_error(m, off.model, held), _held_out_error(m, auto.model, held)
    print(f"\nrelu_chain (uneven ranges): held-out error no CLE {e_off:.4f}, CLE {e_on:.4f}")
    assert e_on < 0.5 * e_off
    st = auto.report_sections["quantization"]["equalization"]
    assert st["applied"] and st["output_error_with"] < st["output_error_without"]


def test_equalization_skips_unsafe_paths():
    b = _B(0)
    x = b.conv("images", 3, 8, act="relu6")
    y = b.conv(x, 8, 8, act="hardswish")
    z = b.conv(y, 8, 8, act="relu")
    t = b.conv(z, 8, 8, k=1)                    # conv3 → relu → conv4: the only safe pair
    b.nodes[-1].output[0] = "out"
    from onnx import TensorProto, helper
    m = b.model([helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 16, 16])],
                [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])
    assert [(p.first, p.second) for p in equalization.find_pairs(m)] == [("conv3", "conv4")]


def test_depthwise_pair_is_exact():
    b = _B(2)
    x = b.conv("images", 3, 8, act="relu")
    y = b.conv(x, 8, 8, group=8, act="relu")
    b.conv(y, 8, 4, k=1)
    b.nodes[-1].output[0] = "out"
    from onnx import TensorProto, helper
    m = b.model([helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 16, 16])],
                [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])
    eq, stats = equalization.equalize(m)
    assert len(stats["pairs"]) == 2
    x = textured(1, 16)
    np.testing.assert_allclose(make_session(eq).run(None, {"images": x})[0],
                               make_session(m).run(None, {"images": x})[0], rtol=1e-4, atol=1e-5)


def test_conv_depths_and_prune():
    m = onnx.shape_inference.infer_shapes(mixed_net())
    from lsc.calib import qdq
    plan = qdq.plan(m, dpu_nodes(m))
    d = bias_correction.conv_depths(m, plan.convs)
    assert d == {"conv1": 1, "conv2": 2, "conv3": 3, "conv4": 4, "head": 5}
    pr = bias_correction.prune(m, ["conv2.a"])
    assert {n.name for n in pr.graph.node} == {"conv1", "conv1.relu", "conv2", "conv2.clip"}
    x = textured(1)
    full = make_session(m).run(None, {"images": x})
    assert make_session(pr).run(None, {"images": x})[0].shape == (1, 8, 32, 32)
    assert len(full) == 2
