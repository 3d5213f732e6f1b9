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


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT, help="compile output directory")
    ap.add_argument("--calib-pool", type=int, default=None, help="passed to lsc compile")
    ap.add_argument("--calib-size", type=int, default=None, help="passed to lsc compile")
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    extra = []
    if args.calib_pool:
        extra += ["--calib-pool", str(args.calib_pool)]
    if args.calib_size:
        extra += ["--calib-size", str(args.calib_size)]
    lsc("compile", str(MODEL.relative_to(ROOT)), "-o", str(args.out), *extra)
    lsc("diff", str(args.out), "-n", "2")


if __name__ == "__main__":
    main()
