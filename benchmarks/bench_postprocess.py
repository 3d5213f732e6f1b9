"""Per-frame YOLOv8-seg post-processing: lsc's YoloSegPostprocessor vs the straightforward path.

Baseline (``lsc.tasks.yoloseg.reference``): numpy decode, ``cv2.dnn.NMSBoxesBatched``,
then every kept mask as sigmoid(coeffs @ protos) over the whole prototype frame, cropped,
one ``cv2.resize`` per mask to the input size, thresholded. Ours: the same detections (checked
here on every scenario) from preallocated buffers, exact greedy NMS in numpy, windowed masks.

Both run on the same synthetic raw outputs (``synthetic_raw_outputs``: all anchors with low
background scores, a sprinkle of weak false positives, clusters of overlapping high-score
boxes per object), in alternating blocks of consecutive frames (two rounds); min and median wall time per frame. Also NMS
alone (GreedyNMS vs NMSBoxesBatched on the same sorted candidates).

    .venv/bin/python benchmarks/bench_postprocess.py [--sizes 320 640] [--repeats 15] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import cv2
import numpy as np

from lsc.tasks.yoloseg.postprocess import YoloSegPostprocessor
from lsc.tasks.yoloseg.reference import cv2_nms, reference_masks, reference_postprocess
from lsc.tasks.yoloseg.synthetic import synthetic_raw_outputs

SCENARIOS = {
    "busy": dict(num_objects=20, cluster=12, weak_fraction=0.005),
    "sparse": dict(num_objects=4, cluster=10, weak_fraction=0.001),
}
NC = 80


def _clock(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def bench(size: int, scenario: str, repeats: int) -> dict:
    hw = (size, size)
    o0, o1 = synthetic_raw_outputs(hw, num_classes=NC, seed=size, **SCENARIOS[scenario])
    pp = YoloSegPostprocessor(hw, NC)
    ours = pp(o0, o1).copy()
    ref = reference_postprocess(o0, o1, hw, NC, nms="cv2")
    same = (np.array_equal(ours.boxes, ref.boxes) and np.array_equal(ours.classes, ref.classes)
            and np.array_equal(ours.scores, ref.scores))
    mask_diff = int((ours.masks != ref.masks).sum()) if same else -1

    # the reference path's first half (decode + cv2 NMS), timed alone and reused for NMS inputs
    def decode_nms():
        pred = o0[0].T
        conf = pred[:, 4 : 4 + NC].max(axis=1)
        cand = np.flatnonzero(conf > np.float32(0.25))
        cand = cand[np.argsort(-conf[cand], kind="stable")]
        p = pred[cand]
        hwh = p[:, 2:4] * np.float32(0.5)
        boxes = np.concatenate([p[:, :2] - hwh, p[:, :2] + hwh], axis=1)
        scores, classes = conf[cand], pred[cand, 4 : 4 + NC].argmax(axis=1)
        return cand, p, boxes, scores, classes, cv2_nms(boxes, scores, classes, 0.7)[:100]

    cand, p, boxes, scores, classes, keep = decode_nms()
    coeffs = np.ascontiguousarray(p[keep, 4 + NC :])
    x1, y1, x2, y2 = (np.ascontiguousarray(boxes[:, c]) for c in range(4))
    area = (x2 - x1) * (y2 - y1)
    cls64 = classes.astype(np.int64)
    nms = pp._nms

    t = {k: [] for k in ("ours", "reference", "ref_decode_nms", "ref_masks", "nms_ours", "nms_cv2")}
    stages = {
        "ours": lambda: pp(o0, o1),
        "reference": lambda: reference_postprocess(o0, o1, hw, NC, nms="cv2"),
        "ref_decode_nms": decode_nms,
        "ref_masks": lambda: reference_masks(o1[0], coeffs, boxes[keep], hw),
        "nms_ours": lambda: nms.run(x1, y1, x2, y2, area, cls64, len(cand)),
        "nms_cv2": lambda: cv2_nms(boxes, scores, classes, 0.7),
    }
    for _ in range(2):  # two rounds of consecutive blocks, each block warmed up by one frame
        for k, fn in stages.items():
            fn()
            t[k].extend(_clock(fn)[0] for _ in range(repeats))
    for k in list(t):
        a = np.asarray(t[k]) * 1e3
        t[k] = {"min_ms": round(float(a.min()), 3), "median_ms": round(float(np.median(a)), 3)}
    return {
        "input": size, "scenario": scenario, "anchors": int(o0.shape[2]), "candidates": int(len(cand)),
        "detections": len(ours), "same_detections_as_reference": bool(same), "mask_pixels_differing": mask_diff,
        "timings": t,
        "speedup_min": round(t["reference"]["min_ms"] / t["ours"]["min_ms"], 2),
        "speedup_median": round(t["reference"]["median_ms"] / t["ours"]["median_ms"], 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[320, 640])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    env = {"cpu_count": os.cpu_count(), "cv2_threads": cv2.getNumThreads(), "numpy": np.__version__,
           "opencv": cv2.__version__, "python": platform.python_version(), "loadavg_start": os.getloadavg()}
    rows = [bench(s, sc, a.repeats) for s in a.sizes for sc in a.scenarios]
    env["loadavg_end"] = os.getloadavg()
    print(f"{'input':>5} {'scenario':>8} {'cand':>5} {'dets':>4} {'same':>5} {'ours ms':>15} {'reference ms':>17} "
          f"{'speedup':>8} {'NMS ours/cv2 ms':>17}")
    for r in rows:
        t = r["timings"]
        print(f"{r['input']:>5} {r['scenario']:>8} {r['candidates']:>5} {r['detections']:>4} {str(r['same_detections_as_reference']):>5} "
              f"{t['ours']['min_ms']:>7.2f}/{t['ours']['median_ms']:<7.2f} {t['reference']['min_ms']:>8.2f}/{t['reference']['median_ms']:<8.2f} "
              f"{r['speedup_min']:>7.1f}x {t['nms_ours']['min_ms']:>7.3f}/{t['nms_cv2']['min_ms']:<7.3f}")
    print("(min/median over repeats; reference = numpy decode + cv2.dnn.NMSBoxesBatched + straightforward numpy masks;"
          f" ref masks alone: {', '.join(str(r['timings']['ref_masks']['min_ms']) for r in rows)} ms)")
    print(json.dumps(env))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"env": env, "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
