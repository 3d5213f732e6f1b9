"""Mask mAP of ONNX models and compiled OUT_DIRs on a lunar split, scored as `lsc eval` scores.

    .venv/bin/python examples/train_lunar/score_compiled.py --json out.json \\
        source=examples/models/yolov8n_seg_lunar_silu_trained_320.onnx \\
        recon=out/silu.lsc norecon=out/silu_off.lsc

Each LABEL=PATH is an ONNX file (run in ONNX Runtime, FP32) or an `lsc compile` OUT_DIR,
which gives three rows: its optimized.onnx (FP32), quantized.onnx (INT8, ORT) and
model.xmodel (INT8, bit-exact DPU simulator) -- the backends of `lsc compile`'s reference
chain. Scoring is lsc eval's (lsc.compiler.evaluate: RGB / 255 feeds, YoloSegPostprocessor
conf 0.001 / IoU 0.7 / 100 detections, native masks, COCO mask mAP) with its bootstrap
(1000 resamples over images, seed 0, paired across rows): every row prints its mask
mAP50-95 with the 95 % interval and its drop relative to the first row with the paired
interval. `lsc eval` itself compiles with default flags only; this scores OUT_DIRs compiled
with any flags (here `--silu-reconstruct off|on|auto`). `--split val` scores the val split.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


from lsc.compiler import evaluate as ev
from lsc.compiler.config import CompileOptions


def split_frames(split: str, count: int, hw: tuple[int, int], data_seed: int):
    """(images, packed ground truth) of the first ``count`` frames of ``split``."""
    return ev.lunar_split(split, count, hw, data_seed)[:2]


def rows_of(entries: list[str]):
    """(label, backend, artifact path) per row."""
    flt, int8 = ev._backend_roles(CompileOptions.backend)
    rows = []
    for e in entries:
        label, sep, path = e.partition("=")
        if not sep:
            sys.exit(f"error: expected LABEL=PATH, got {e!r}")
        path = Path(path)
        if path.is_dir():
            rows.append((f"{label}:{flt.name}", flt, path / flt.artifact))
            rows += [(f"{label}:{b.name}", b, path / b.artifact) for b in int8]
        else:
            rows.append((label, flt, path))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--split", default="test", choices=["test", "val"])
    p.add_argument("--count", type=int, default=100, help="frames of the split")
    p.add_argument("--imgsz", type=int, default=320)
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--json", required=True, help="write the rows here")
    p.add_argument("entries", nargs="+", help="LABEL=model.onnx or LABEL=OUT_DIR; the first is the reference")
    a = p.parse_args(argv)
    images, gts = split_frames(a.split, a.count, (a.imgsz, a.imgsz), a.data_seed)
    weights = ev.bootstrap_weights(a.count, ev.BOOTSTRAP_RESAMPLES, ev.BOOTSTRAP_SEED)
    scorer = ev._Scorer("images", ("output0", "output1"), images, gts, keep=0, weights=weights)
    out, ref_m, ref_bt = {}, None, None
    for label, backend, path in rows_of(a.entries):
        t0 = time.perf_counter()
        m, _ = scorer.score(backend.load(path).run)
        bt = scorer.last_boot["map50_95"]
        if ref_bt is None:
            ref_m, ref_bt = m["map50_95"], bt
        r = out[label] = {
            "path": str(path), "map50_95": m["map50_95"], "map50_95_ci": ev._interval(bt),
            "map50": m["map50"], "mean_iou": m["mean_iou"], "per_class_ap": m["per_class_ap"],
            "drop_pct": 100 * (ref_m - m["map50_95"]) / ref_m,
            "drop_pct_ci": ev._interval(100 * (ref_bt - bt) / ref_bt),
            "seconds": round(time.perf_counter() - t0, 1)}
        lo, hi = r["map50_95_ci"]
        dlo, dhi = r["drop_pct_ci"]
        print(f"{label:24s} mask mAP50-95 {r['map50_95']:.4f} [{lo:.4f}, {hi:.4f}]  mAP50 {r['map50']:.4f}  "
              f"drop {r['drop_pct']:+.2f} % [{dlo:+.2f}, {dhi:+.2f}]", flush=True)
    Path(a.json).write_text(json.dumps({"split": a.split, "count": a.count, "data_seed": a.data_seed,
                                        "bootstrap": {"resamples": ev.BOOTSTRAP_RESAMPLES,
                                                      "seed": ev.BOOTSTRAP_SEED},
                                        "rows": out}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
