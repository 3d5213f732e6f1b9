"""The checked-in trained lunar model learned: its FP32 mask mAP on the synthetic test split.

Scored the way ``lsc eval`` scores (``lsc.compiler.evaluate``: test split of data seed 0,
RGB / 255 feeds, YoloSegPostprocessor conf 0.001 / IoU 0.7 / 100 detections / native
masks, COCO mask mAP), on the first ``FRAMES`` test frames in ONNX Runtime with
optimizations off. Measured when the model was checked in (50 epochs, the last 24 at
320²; examples/models/README.md): mask mAP50-95 0.618, mAP50 0.897, instances of >= 256 px
0.769 on these 20 frames (0.595 / 0.880 on the 100-frame split). The floors sit just
below, and far above an untrained or broken model (~0.0) or proto-resolution masks (0.427
on these frames).
"""

from pathlib import Path

import onnx
import pytest

from lsc.compiler.evaluate import _Scorer, lunar_test_split
from lsc.ir.ort import make_session

IMGSZ = 320
MODEL = (Path(__file__).resolve().parents[2] / "examples" / "models"
         / f"yolov8n_seg_lunar_trained_{IMGSZ}.onnx")
FRAMES = 20
MAP50_95_FLOOR = 0.60
MAP50_FLOOR = 0.88
LARGE_MAP50_95_FLOOR = 0.75     # instances of >= 256 px (lsc.compiler.evaluate.AREA_RANGES)


def score_onnx(path: Path, frames: int = FRAMES, imgsz: int = IMGSZ) -> dict:
    """lsc eval's mask metrics of the ONNX model ``path`` on the first ``frames`` lunar test
    frames, run in ORT (also used by test_silu_trained_model.py)."""
    sess = make_session(str(path), threads=1)
    name = sess.get_inputs()[0].name
    images, gts, _, _ = lunar_test_split(frames, (imgsz, imgsz), data_seed=0)
    scorer = _Scorer(name, ("output0", "output1"), images, gts, keep=0)
    outs = [o.name for o in sess.get_outputs()]
    metrics, _ = scorer.score(lambda feed: dict(zip(outs, sess.run(None, feed))))
    return metrics


@pytest.fixture(scope="module")
def scored():
    return score_onnx(MODEL)


def test_trained_model_contract():
    assert MODEL.stat().st_size <= 20 * 1024 * 1024
    m = onnx.load(str(MODEL))
    dims = lambda v: [d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    anchors = sum((IMGSZ // s) ** 2 for s in (8, 16, 32))
    assert [dims(i) for i in m.graph.input] == [[1, 3, IMGSZ, IMGSZ]]
    assert {o.name: dims(o) for o in m.graph.output} == {
        "output0": [1, 38, anchors], "output1": [1, 32, IMGSZ // 4, IMGSZ // 4]}
    # DPU-ready form: HardSwish activations, additive attention (no Sigmoid gates, no
    # SiLU); the one Sigmoid is the class-score head.
    ops = [n.op_type for n in m.graph.node]
    assert ops.count("HardSwish") >= 60 and ops.count("Sigmoid") == 1


def test_trained_model_mask_map(scored):
    assert scored["map50_95"] >= MAP50_95_FLOOR, scored
    assert scored["map50"] >= MAP50_FLOOR, scored
    assert scored["by_area"]["area>=256"]["map50_95"] >= LARGE_MAP50_95_FLOOR, scored
    assert scored["num_matched"] > 0
