"""A small compiled OUT_DIR for the campaign tests: images (1,3,16,16) → Conv 3x3 (8) → Relu →
Conv 3x3 (8) → Relu → Conv 1x1 (4); seeded weights, calibration of 2 of 4 scenes (seconds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from lsc.compiler.config import CompileOptions
from lsc.compiler.driver import compile_model


def three_conv_model(seed: int = 0) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    inits = {"w1": rng.normal(0, 0.3, (8, 3, 3, 3)), "b1": rng.normal(0, 0.1, 8),
             "w2": rng.normal(0, 0.2, (8, 8, 3, 3)), "b2": rng.normal(0, 0.1, 8),
             "w3": rng.normal(0, 0.3, (4, 8, 1, 1))}
    nodes = [helper.make_node("Conv", ["images", "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
             helper.make_node("Conv", ["r1", "w2", "b2"], ["c2"], name="conv2", pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c2"], ["r2"], name="relu2"),
             helper.make_node("Conv", ["r2", "w3"], ["out"], name="conv3")]
    graph = helper.make_graph(
        nodes, "three_conv", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 16, 16])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4, 16, 16])],
        [numpy_helper.from_array(np.asarray(a, np.float32), n) for n, a in inits.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def compile_model_to(tmp: Path, stem: str, model) -> Path:
    """``model`` saved as TMP/<stem>.onnx and compiled (built-in scenes, K=2 of 4) into
    TMP/<stem>.lsc, which is returned."""
    src = tmp / f"{stem}.onnx"
    onnx.save(model, str(src))
    out = tmp / f"{stem}.lsc"
    compile_model(CompileOptions(model=src, out_dir=out, calib_pool=4, calib_size=2), log=lambda m: None)
    return out


def compile_small(tmp: Path, seed: int = 0) -> Path:
    return compile_model_to(tmp, f"three_conv_{seed}", three_conv_model(seed))
