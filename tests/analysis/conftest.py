"""Compiled tiny models and fixed CPU measurement records for the criticality tests.

The CPU side is a record written into OUT_DIR, exactly as ``lsc criticality`` writes it after
measuring (lsc.analysis.footprint), so these tests depend only on deterministic inputs; one
test (test_cli.py) runs the real measurement.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.analysis import footprint
from lsc.compiler.config import CompileOptions
from lsc.compiler.driver import compile_model

MiB = 1 << 20


def two_conv_model(mid: int = 8) -> onnx.ModelProto:
    """images (1,3,16,16) → Conv 3x3 (``mid`` channels) → Relu → Conv 1x1 (4) → out; seeded."""
    rng = np.random.default_rng(0)
    w1 = rng.normal(0, 0.3, (mid, 3, 3, 3)).astype(np.float32)
    b1 = rng.normal(0, 0.1, mid).astype(np.float32)
    w2 = rng.normal(0, 0.3, (4, mid, 1, 1)).astype(np.float32)
    nodes = [helper.make_node("Conv", ["images", "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
             helper.make_node("Conv", ["r1", "w2"], ["out"], name="conv2")]
    graph = helper.make_graph(
        nodes, "two_conv", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 16, 16])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4, 16, 16])],
        [numpy_helper.from_array(a, n) for a, n in ((w1, "w1"), (b1, "b1"), (w2, "w2"))])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def compile_tiny(tmp: Path, mid: int = 8) -> Path:
    src = tmp / f"two_conv_{mid}.onnx"
    onnx.save(two_conv_model(mid), str(src))
    out = tmp / f"two_conv_{mid}.lsc"
    compile_model(CompileOptions(model=src, out_dir=out, calib_pool=4, calib_size=2), log=lambda m: None)
    return out


def write_record(out_dir: Path, post: bool = True) -> dict:
    """A fixed CPU measurement record for ``out_dir``'s binary (the shape footprint writes)."""
    sha = hashlib.sha256((out_dir / "model.xmodel").read_bytes()).hexdigest()
    rec = {"version": footprint.RECORD_VERSION, "artifact": "model.xmodel", "artifact_sha256": sha,
           "measured_on": {"machine": "test", "python": "3.11", "frames": 3},
           "static_bytes": {"backbone": 40 * MiB, "opencv": 20 * MiB, "math": 10 * MiB,
                            "dpu_runtime": 30 * MiB},
           "libraries": {}, "emulation_bytes": 0,
           "host_seconds": {"before_accelerator": 0.001, "after_accelerator": 0.002},
           "postprocess": None}
    if post:
        rec["postprocess"] = {
            "reference": {"static_bytes": 0, "dynamic_peak_bytes": 24 * MiB, "seconds": 0.05,
                          "split": {"opencv": 0.1, "math": 0.2, "postproc": 0.7}},
            "lsc": {"static_bytes": 20 * MiB, "dynamic_peak_bytes": 4096, "seconds": 0.025,
                    "split": {"opencv": 0.0, "math": 0.1, "postproc": 0.9}}}
    (out_dir / footprint.RECORD_NAME).write_text(json.dumps(rec, sort_keys=True))
    return rec


@pytest.fixture(scope="session")
def tiny_out(tmp_path_factory) -> Path:
    out = compile_tiny(tmp_path_factory.mktemp("crit"), 8)
    write_record(out)
    return out


@pytest.fixture(scope="session")
def tiny_out_wide(tmp_path_factory) -> Path:
    out = compile_tiny(tmp_path_factory.mktemp("crit_wide"), 16)
    write_record(out)
    return out
