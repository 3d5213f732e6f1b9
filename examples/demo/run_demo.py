"""`make demo`: compile the bundled example model and show what every stage did.

Runs `lsc compile` on examples/models/yolov8n_seg_lunar_320.onnx with the embedded default
calibration source (synthetic lunar scenes), which prints the pass log and the CPU-fallback
report, then `lsc diff` on the output directory (the DPU simulator vs the ONNX Runtime
reference on the same inputs).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "examples" / "models" / "yolov8n_seg_lunar_320.onnx"
OUT = ROOT / "out" / "demo" / "yolov8n_seg_lunar_320.lsc"


def lsc(*args: str) -> None:
    cmd = [sys.executable, "-m", "lsc.cli", *args]
    print("$ lsc " + " ".join(args), flush=True)
    rc = subprocess.call(cmd, cwd=ROOT)
    if rc != 0:
        sys.exit(rc)


def main() -> None:
    OUT.parent.mkdir(parents=True, exist_ok=True)
    lsc("compile", str(MODEL.relative_to(ROOT)), "-o", str(OUT.relative_to(ROOT)))
    if (OUT / "model.xmodel").exists():
        lsc("diff", str(OUT.relative_to(ROOT)), "-n", "2")


if __name__ == "__main__":
    main()
