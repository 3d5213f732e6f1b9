"""ONNX export of the test models: ORT equivalence with torch, graph form, determinism."""

from __future__ import annotations

import hashlib
from collections import Counter

import numpy as np
import onnx
import pytest
import torch

from lsc.errors import LscInputError
from lsc.ir.graph import get_constant, initializer_map, producers
from lsc.ir.ort import make_session
from lsc.models.export import export_onnx, export_yolov8_seg
from lsc.models.init import single_thread
from lsc.models.yolov8_seg import build_yolov8_seg

TINY = dict(nc=2, width=0.0625)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    with single_thread():
        yield


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Tiny YOLOv8-seg exports shared by the tests: name → (path, model, torch module)."""
    root = tmp_path_factory.mktemp("yolo")
    cases = {"static": dict(), "se": dict(attention="se"), "additive": dict(attention="additive"),
             "se_hard": dict(attention="se", gate="hardsigmoid", act="hardswish"),
             "dynamic": dict(dynamic=True), "dynamic_additive": dict(dynamic=True, attention="additive")}
    out = {}
    with single_thread():
        for name, kw in cases.items():
            path = root / f"{name}.onnx"
            model = export_yolov8_seg(path, "n", imgsz=64, **TINY, **kw)
            module = build_yolov8_seg("n", **TINY, **{k: v for k, v in kw.items() if k != "dynamic"})
            out[name] = (path, model, module)
    return out


def torch_outputs(module, x: np.ndarray) -> list[np.ndarray]:
    with torch.no_grad():
        return [t.numpy() for t in module(torch.from_numpy(x))]


def assert_close(got: list[np.ndarray], ref: list[np.ndarray]) -> None:
    """Same shape and dtype; |got - ref| <= 1e-4 · max(1, max|ref|) per output.

    The tolerance is scale-relative: output0 holds box coordinates in pixels (hundreds),
    and after ~70 float32 layers torch and ORT differ by a few 1e-6 of the output's
    range (float32 torch itself differs from float64 torch by as much)."""
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        assert g.shape == r.shape and g.dtype == r.dtype == np.float32
        tol = 1e-4 * max(1.0, float(np.abs(r).max()))
        assert float(np.abs(g - r).max()) <= tol


def ops(model: onnx.ModelProto) -> Counter:
    return Counter(n.op_type for n in model.graph.node)


def image(shape, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).random(shape, dtype=np.float32)


@pytest.mark.parametrize("name", ["static", "se", "additive", "se_hard"])
def test_static_export_matches_torch(exports, name):
    path, model, module = exports[name]
    sess = make_session(str(path))
    assert [i.name for i in sess.get_inputs()] == ["images"]
    assert sess.get_inputs()[0].shape == [1, 3, 64, 64]
    assert [o.name for o in sess.get_outputs()] == ["output0", "output1"]
    assert [o.shape for o in sess.get_outputs()] == [[1, 38, 84], [1, 32, 16, 16]]
    x = image((1, 3, 64, 64))
    assert_close(sess.run(None, {"images": x}), torch_outputs(module, x))


def test_static_export_is_const_folded_and_keeps_batchnorm(exports):
    _, model, _ = exports["static"]
    counts = ops(model)
    for op in ("Shape", "Range", "Gather", "Expand", "ConstantOfShape", "Identity"):
        assert counts[op] == 0, op
    assert counts["BatchNormalization"] == 66
    inits = initializer_map(model.graph)
    bn = next(n for n in model.graph.node if n.op_type == "BatchNormalization")
    mean = get_constant(model.graph, bn.input[3], inits)
    var = get_constant(model.graph, bn.input[4], inits)
    assert np.abs(mean).max() > 1e-3 and np.abs(var - 1).max() > 1e-3
    assert counts["Sigmoid"] >= counts["Mul"] - 2  # SiLU exported as Sigmoid + Mul


def test_dynamic_export_has_shape_ops_and_runs_at_other_sizes(exports):
    path, model, module = exports["dynamic"]
    dims = [d.dim_param or d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["batch", 3, "height", "width"]
    counts = ops(model)
    for op in ("Shape", "Gather", "Range", "Expand", "ConstantOfShape"):
        assert counts[op] > 0, op
    sess = make_session(str(path))
    for shape in [(1, 3, 64, 64), (2, 3, 96, 128)]:
        x = image(shape, seed=shape[2])
        got = sess.run(None, {"images": x})
        n, _, h, w = shape
        assert got[0].shape == (n, 38, (h // 8) * (w // 8) + (h // 16) * (w // 16) + (h // 32) * (w // 32))
        assert got[1].shape == (n, 32, h // 4, w // 4)
        assert_close(got, torch_outputs(module, x))


def test_dynamic_additive_export_resizes_to_every_size(exports):
    path, model, module = exports["dynamic_additive"]
    sess = make_session(str(path))
    x = image((1, 3, 96, 64), seed=5)
    assert_close(sess.run(None, {"images": x}), torch_outputs(module, x))


def _is_silu(node, prods) -> bool:
    """Mul(x, Sigmoid(x)) in either input order."""
    for a, b in ((0, 1), (1, 0)):
        p = prods.get(node.input[b])
        if p is not None and p.op_type == "Sigmoid" and p.input[0] == node.input[a]:
            return True
    return False


def _activation_muls(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    """Mul nodes whose two inputs are both computed (neither a constant), minus SiLUs."""
    prods = producers(model.graph)
    inits = initializer_map(model.graph)
    result = []
    for node in model.graph.node:
        if node.op_type != "Mul":
            continue
        computed = [i for i in node.input if i not in inits and
                    not (i in prods and prods[i].op_type == "Constant")]
        if len(computed) == 2 and not _is_silu(node, prods):
            result.append(node)
    return result


def test_se_export_has_four_sigmoid_gates(exports):
    _, model, _ = exports["se"]
    prods = producers(model.graph)
    gates = _activation_muls(model)
    assert len(gates) == 4
    for mul in gates:
        gate = next(prods[i] for i in mul.input if prods[i].op_type == "Sigmoid")
        chain = prods[gate.input[0]]                       # Conv
        assert chain.op_type == "Conv"
        assert prods[chain.input[0]].op_type == "Relu"
        fc1 = prods[prods[chain.input[0]].input[0]]
        assert fc1.op_type == "Conv" and prods[fc1.input[0]].op_type == "GlobalAveragePool"


def test_hardsigmoid_gate_and_hardswish_export_as_single_ops(exports):
    _, model, _ = exports["se_hard"]
    counts = ops(model)
    assert counts["HardSwish"] == counts["BatchNormalization"] == 66  # one per Conv block
    assert counts["Sigmoid"] == 1                                       # only the class scores
    prods = producers(model.graph)
    gates = _activation_muls(model)
    assert len(gates) == 4
    assert all(any(prods[i].op_type == "HardSigmoid" for i in m.input) for m in gates)


def test_additive_export_has_no_activation_product_and_no_expand(exports):
    _, model, _ = exports["additive"]
    assert _activation_muls(model) == []
    counts = ops(model)
    assert counts["Expand"] == 0
    prods = producers(model.graph)
    adds = []
    for node in model.graph.node:
        if node.op_type == "Resize" and prods[node.input[0]].op_type == "Conv":
            fc2 = prods[node.input[0]]
            assert prods[prods[fc2.input[0]].input[0]].op_type == "Conv"
            adds.append(node)
    assert len(adds) == 4
    for node in adds:
        scales = get_constant(model.graph, node.input[2])
        assert scales is not None and np.all(scales == np.round(scales))


@pytest.mark.parametrize("name, kw", [("se", dict(attention="se")), ("dynamic", dict(dynamic=True))])
def test_export_is_byte_identical(tmp_path, exports, name, kw):
    path = tmp_path / "again.onnx"
    export_yolov8_seg(path, "n", imgsz=64, **TINY, **kw)
    first = hashlib.sha256(exports[name][0].read_bytes()).hexdigest()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == first


def test_checker_passes_and_opset_is_honoured(tmp_path):
    path = tmp_path / "o13.onnx"
    model = export_yolov8_seg(path, "n", imgsz=64, opset=13, act="relu", **TINY)
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [13]


def test_fold_bn_removes_batchnorm_and_keeps_outputs(tmp_path, exports):
    path = tmp_path / "fused.onnx"
    model = export_yolov8_seg(path, "n", imgsz=64, fold_bn=True, **TINY)
    assert ops(model)["BatchNormalization"] == 0
    x = image((1, 3, 64, 64), seed=9)
    assert_close(make_session(str(path)).run(None, {"images": x}), torch_outputs(exports["static"][2], x))


def test_export_onnx_generic_module_and_bad_arguments(tmp_path):
    module = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.ReLU())
    model = export_onnx(module, tmp_path / "c.onnx", (1, 3, 8, 8))
    assert [o.name for o in model.graph.output] == ["output0"]
    with pytest.raises(LscInputError, match="input_shape"):
        export_onnx(module, tmp_path / "bad.onnx", (3, 8, 8))
    with pytest.raises(LscInputError, match="output names"):
        export_onnx(module, tmp_path / "bad.onnx", (1, 3, 8, 8), output_names=["a", "b"])
    with pytest.raises(LscInputError, match="multiples of 32"):
        export_yolov8_seg(tmp_path / "bad.onnx", "n", imgsz=48, **TINY)
    assert not (tmp_path / "bad.onnx").exists()
