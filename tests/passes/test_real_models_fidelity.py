"""INT8 fidelity of a released model on inputs of its own kind (issue 12): PP-OCRv4 det
(rapidocr-onnxruntime wheel, tests/public_models.py) compiled with the default passes (one DPU
subgraph), calibrated on synthetic scene-text images (lsc.data.documents) with rapidocr's own
pre-processing, keeps the FP32 text map on held-out text images: the IoU of the probability
maps binarized at 0.3 (PaddleOCR's DB threshold), pooled over the images (Σ intersection /
Σ union), is above a measured floor.

Small for the 2-core CI: 128x128 input, 4 calibration and 4 held-out images. The floor is
what docs/passes.md reports at this size (benchmarks/bench_legalize.py measures the full
figures) less a margin; a quantizer that loses the text map (e.g. wrong positions on the
sigmoid's input, a broken DPU-exact rewrite) falls far below it.
"""

from __future__ import annotations

import cv2
import numpy as np

SIZE = 128
RENDER = (256, 256)          # rendered larger, then resized as rapidocr resizes its input
CALIB, HELD_OUT = range(4), range(100_000, 100_004)
IOU_FLOOR = 0.80             # measured 0.9387 (docs/passes.md, issue 12), less a margin


def _feed(index: int) -> np.ndarray:
    """rapidocr DetPreProcess at a fixed size: resize, (x/255 - 0.5)/0.5, BGR, NCHW."""
    from lsc.data.documents import text_image

    img = cv2.resize(text_image(index, 0, RENDER).image, (SIZE, SIZE)).astype(np.float32)
    return ((img / 255.0 - 0.5) / 0.5).transpose(2, 0, 1)[None].astype(np.float32)


def _inter_union(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    a, b = a > 0.3, b > 0.3
    return int(np.logical_and(a, b).sum()), int(np.logical_or(a, b).sum())


def test_ppocrv4_int8_text_map_iou_on_synthetic_text(tmp_path):
    from lsc.backends import registry
    from lsc.compiler.config import CompileOptions
    from lsc.compiler.driver import compile_model
    from tests.public_models import public_model

    calib = tmp_path / "calib.npz"
    np.savez(calib, x=np.concatenate([_feed(i) for i in CALIB]))
    out = tmp_path / "ocr"
    rep = compile_model(CompileOptions(model=public_model("ppocrv4-det"), out_dir=out,
                                       input_shapes={"x": (1, 3, SIZE, SIZE)}, calib=calib,
                                       calib_pool=4, calib_size=4, fidelity_samples=2),
                        log=lambda m: None).report
    assert sum(1 for s in rep["partition"]["subgraphs"] if s["device"] == "DPU") == 1
    fp32 = registry.get("fp32")
    ort = registry.get("ort")
    ref_run, q_run = fp32.load(out / fp32.artifact), ort.load(out / ort.artifact)
    iu, text = [], []
    for i in HELD_OUT:
        f = {"x": _feed(i)}
        ref = next(iter(ref_run.run(f).values()))
        got = next(iter(q_run.run(f).values()))
        text.append(float((ref > 0.3).mean()))
        iu.append(_inter_union(ref, got))
    assert np.mean(text) > 0.01, text    # the FP32 model finds text: the IoU is not vacuous
    pooled = sum(i for i, _ in iu) / sum(u for _, u in iu)
    print(f"pooled map IoU {pooled:.4f}, per image {[round(i / u, 4) for i, u in iu]}")
    assert pooled > IOU_FLOOR, iu
