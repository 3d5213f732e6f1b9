"""Shared fixtures: tiny models written to tmp files."""

from __future__ import annotations

import contextlib
import importlib.util
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from hypothesis import settings
from onnx import TensorProto, helper, numpy_helper

# Fuzz tests draw their examples from a fixed seed: the suite gives the same verdict on every
# run (a new failure is found by raising max_examples locally, not by chance in CI).
settings.register_profile("lsc", derandomize=True, print_blob=True)
settings.load_profile("lsc")


def tiny_conv_model(dynamic: bool = False, opset: int = 17) -> onnx.ModelProto:
    """images (1,3,16,16) → Conv 3x3 → BN → Relu → Conv 1x1 → out; seeded weights."""
    rng = np.random.default_rng(0)
    w1 = rng.normal(0, 0.3, (8, 3, 3, 3)).astype(np.float32)
    b1 = rng.normal(0, 0.1, 8).astype(np.float32)
    w2 = rng.normal(0, 0.3, (4, 8, 1, 1)).astype(np.float32)
    scale = rng.uniform(0.5, 1.5, 8).astype(np.float32)
    bias = rng.normal(0, 0.1, 8).astype(np.float32)
    mean = rng.normal(0, 0.1, 8).astype(np.float32)
    var = rng.uniform(0.5, 1.5, 8).astype(np.float32)
    inits = [numpy_helper.from_array(a, n) for a, n in
             [(w1, "w1"), (b1, "b1"), (w2, "w2"), (scale, "s"), (bias, "bb"), (mean, "m"),
              (var, "v")]]
    nodes = [
        helper.make_node("Conv", ["images", "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1]),
        helper.make_node("BatchNormalization", ["c1", "s", "bb", "m", "v"], ["bn1"], name="bn1"),
        helper.make_node("Relu", ["bn1"], ["r1"], name="relu1"),
        helper.make_node("Conv", ["r1", "w2"], ["out"], name="conv2"),
    ]
    dims = ["N", 3, "H", "W"] if dynamic else [1, 3, 16, 16]
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, dims)],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", 4, "H", "W"] if dynamic else [1, 4, 16, 16])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8
    return model


@pytest.fixture
def tiny_model_path(tmp_path):
    p = tmp_path / "tiny.onnx"
    onnx.save(tiny_conv_model(), str(p))
    return p


@pytest.fixture
def tiny_dynamic_model_path(tmp_path):
    p = tmp_path / "tiny_dyn.onnx"
    onnx.save(tiny_conv_model(dynamic=True), str(p))
    return p


def dpu_finalize():
    """The DPU backend's QuantScheme.finalize (the DPU-exact rewrite), found through the
    registry as the driver finds it: tests that quantize directly and check the DPU-exact
    form pass it as ``QuantConfig(finalize=...)``."""
    from lsc.backends import registry

    return registry.get("dpu").quant_scheme(None).finalize


@contextlib.contextmanager
def bench_module(name: str):
    """benchmarks/<name>.py imported as module ``name`` (registered in sys.modules while the
    caller holds it, so the benchmark's own dataclasses and pickles resolve), for the tests of
    a benchmark's metrics."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        del sys.modules[name]
