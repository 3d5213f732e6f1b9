"""The bundled example models in examples/models/: present, small, the documented form."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import pytest

from lsc.ir.ort import make_session

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "examples" / "models"


def dims(value_info) -> list[int]:
    return [d.dim_value for d in value_info.type.tensor_type.shape.dim]


def test_yolov8n_seg_lunar_320_is_the_documented_model():
    path = MODELS / "yolov8n_seg_lunar_320.onnx"
    assert path.stat().st_size < 15e6
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [17]
    assert [(i.name, dims(i)) for i in model.graph.input] == [("images", [1, 3, 320, 320])]
    assert [(o.name, dims(o)) for o in model.graph.output] == [("output0", [1, 38, 2100]),
                                                               ("output1", [1, 32, 80, 80])]
    counts = Counter(n.op_type for n in model.graph.node)
    assert counts["GlobalAveragePool"] == 4 and counts["BatchNormalization"] == 66
    x = np.random.default_rng(0).random((1, 3, 320, 320), dtype=np.float32)
    out0, out1 = make_session(model).run(None, {"images": x})
    assert np.isfinite(out0).all() and np.isfinite(out1).all()
    assert ((out0[0, 4:6] >= 0) & (out0[0, 4:6] <= 1)).all()


def test_mobilenetv3_hs_opset11_is_the_documented_model():
    path = MODELS / "mobilenetv3_hs_opset11.onnx"
    assert path.stat().st_size < 15e6
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [11]
    assert [(i.name, dims(i)) for i in model.graph.input] == [("images", [1, 3, 224, 224])]
    counts = Counter(n.op_type for n in model.graph.node)
    assert counts["Clip"] == 18 and counts["HardSigmoid"] == 9
    x = np.random.default_rng(0).random((1, 3, 224, 224), dtype=np.float32)
    (maps,) = make_session(model).run(None, {"images": x})
    assert maps.shape == (1, 1, 14, 14) and np.isfinite(maps).all()


@pytest.mark.heavy
def test_make_models_reproduces_the_bundle_byte_for_byte():
    result = subprocess.run([sys.executable, str(MODELS / "make_models.py"), "--check"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
