"""The checked-in SiLU variant of the trained lunar model: its form and FP32 mask mAP.

``examples/models/yolov8n_seg_lunar_silu_trained_320.onnx``: the layout of
``yolov8n_seg_lunar_trained_320.onnx`` (additive attention, 320²) with SiLU activations,
warm-started from that model's HardSwish weights and fine-tuned 4 epochs with SiLU
(examples/models/README.md). Scored as tests/examples/test_trained_model.py scores the
HardSwish model (lsc eval's scorer, first ``FRAMES`` test frames, ORT). Measured when it was
checked in: mask mAP50-95 0.626, mAP50 0.895, instances of >= 256 px 0.775 on these 20
frames (0.597 / 0.878 on the 100-frame split). The floors sit just below.
"""

from collections import Counter
from pathlib import Path

import onnx
import pytest

from test_trained_model import score_onnx

IMGSZ = 320
MODELS = Path(__file__).resolve().parents[2] / "examples" / "models"
MODEL = MODELS / f"yolov8n_seg_lunar_silu_trained_{IMGSZ}.onnx"
FRAMES = 20
MAP50_95_FLOOR = 0.61
MAP50_FLOOR = 0.88
LARGE_MAP50_95_FLOOR = 0.76     # instances of >= 256 px (lsc.compiler.evaluate.AREA_RANGES)


@pytest.fixture(scope="module")
def scored():
    return score_onnx(MODEL, FRAMES, IMGSZ)


def test_silu_model_is_the_hardswish_layout_with_silu():
    assert MODEL.stat().st_size <= 20 * 1024 * 1024
    m = onnx.load(str(MODEL))
    dims = lambda v: [d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    assert [dims(i) for i in m.graph.input] == [[1, 3, IMGSZ, IMGSZ]]
    assert {o.name: dims(o) for o in m.graph.output} == {
        "output0": [1, 38, 2100], "output1": [1, 32, IMGSZ // 4, IMGSZ // 4]}
    ops = Counter(n.op_type for n in m.graph.node)
    # SiLU as Sigmoid + Mul in each of the 66 Conv blocks, plus the class-score Sigmoid
    assert ops["HardSwish"] == 0 and ops["Sigmoid"] == 67 and ops["Mul"] == 67
    assert ops["BatchNormalization"] == 66 and ops["GlobalAveragePool"] == 4
    hs = onnx.load(str(MODELS / f"yolov8n_seg_lunar_trained_{IMGSZ}.onnx"))
    shapes = lambda g: {t.name: tuple(t.dims) for t in g.initializer}  # noqa: E731
    assert shapes(m.graph) == shapes(hs.graph)   # the same parameters, name for name


def test_silu_model_mask_map(scored):
    assert scored["map50_95"] >= MAP50_95_FLOOR, scored
    assert scored["map50"] >= MAP50_FLOOR, scored
    assert scored["by_area"]["area>=256"]["map50_95"] >= LARGE_MAP50_95_FLOOR, scored
