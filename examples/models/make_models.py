"""Regenerate the bundled example models in this folder (deterministic, seed 0).

    .venv/bin/python examples/models/make_models.py [--out DIR] [--check]

- yolov8n_seg_lunar_320.onnx: YOLOv8n-seg, nc=2 (rock, crater), SiLU, SE attention after
  each neck C2f, static 1x3x320x320, opset 17, untrained (seeded init).
- mobilenetv3_hs_opset11.onnx: MobileNetV3-small-style detector, hardswish spelled
  x*clip(x+3,0,6)/6, HardSigmoid SE gates, static 1x3x224x224, opset 11.

``--check`` regenerates into a temporary folder and exits 1 if any bundled file's bytes
differ from the fresh export (so a test or CI can prove the bundle is reproducible).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from lsc.models.export import export_mobilenetv3, export_yolov8_seg  # noqa: E402

MODELS = {
    "yolov8n_seg_lunar_320.onnx": lambda p: export_yolov8_seg(
        p, "n", imgsz=320, nc=2, act="silu", attention="se", seed=0, dynamic=False, opset=17),
    "mobilenetv3_hs_opset11.onnx": lambda p: export_mobilenetv3(
        p, imgsz=224, opset=11, seed=0, dynamic=False),
}


def make(out: Path) -> dict[str, str]:
    """Export every model into ``out``; returns file name → sha256."""
    out.mkdir(parents=True, exist_ok=True)
    digests = {}
    for name, build in MODELS.items():
        build(out / name)
        digests[name] = hashlib.sha256((out / name).read_bytes()).hexdigest()
    return digests


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE)
    parser.add_argument("--check", action="store_true",
                        help="compare fresh exports with the files in --out; exit 1 on a difference")
    args = parser.parse_args(argv)
    if not args.check:
        for name, digest in make(args.out).items():
            size = (args.out / name).stat().st_size
            print(f"{name}  {size / 1e6:.2f} MB  sha256 {digest}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = make(Path(tmp))
    bad = 0
    for name, digest in fresh.items():
        path = args.out / name
        have = hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else "missing"
        status = "ok" if have == digest else "DIFFERS"
        bad += status != "ok"
        print(f"{name}  {status}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
