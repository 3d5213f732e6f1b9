"""Compile the checked-in lunar model, run it in the DPU simulator on a built-in scene,
post-process and print the detections: the Python API (docs/api.md) in a dozen lines.

    python examples/api/compile_and_run.py [OUT_DIR]
"""

import sys
from pathlib import Path

import lsc
from lsc.data.lunar import CLASS_NAMES

ROOT = Path(__file__).resolve().parents[2]
out_dir = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "out" / "api_example.lsc"

result = lsc.compile(ROOT / "examples/models/yolov8n_seg_lunar_trained_320.onnx", out_dir,
                     calib_size=4, calib_pool=8, log=print,       # a small calibration,
                     reconstruct=False)                           # nearest rounding: seconds
print(f"{len(result.fallbacks)} CPU fallbacks, {100 * result.dpu_mac_fraction:.1f} % of MACs on the DPU")
runner = lsc.load(result.out_dir)                                 # model.xmodel, the DPU simulator
image = lsc.scene(seed=3, size=(320, 320)).image                  # a built-in lunar scene
outputs = runner(lsc.image_feed(runner, image))
detections = lsc.yoloseg_postprocessor(outputs, image.shape[:2])(outputs["output0"], outputs["output1"])
for box, score, cls, mask in zip(detections.boxes, detections.scores, detections.classes, detections.masks):
    print(f"{CLASS_NAMES[cls]:<7} {score:.2f}  box {' '.join(f'{v:.0f}' for v in box)}  mask {mask.sum()} px")
