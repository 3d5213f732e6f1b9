"""Synthetic lunar scene generator: milliseconds per frame.

Renders N frames (distinct seeds, default SceneParams) at each size and reports, per
path, the median and best wall-clock time and the median process CPU time (all threads):

- ``generate_scene``: image + instance masks/boxes (the dataset path),
- ``render_image``: image only (what ``LunarSource`` does for calibration),
- ``LunarSource.feed``: render + float32 NCHW conversion (one calibration feed),
- ``write_dataset``: whole-pipeline wall time per written frame (frames / 2 train frames).

The median is the figure to quote; on a shared machine compare the best (minimum) times.

    .venv/bin/python benchmarks/bench_lunar.py [--frames 40] [--sizes 320 640] [--cv2-threads N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import cv2

from lsc.data.lunar import LunarSource, generate_scene, render_image, write_dataset


def _time(fn, seeds):
    wall, cpu = [], []
    for s in seeds:
        t, c = time.perf_counter(), time.process_time()
        fn(s)
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return {"median_ms": round(statistics.median(wall), 2), "min_ms": round(min(wall), 2),
            "cpu_median_ms": round(statistics.median(cpu), 2)}


def time_dataset(frames: int, n: int) -> dict:
    """Seconds to write ``frames`` train frames (PNG + YOLO + COCO) at n x n, per frame."""
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        write_dataset(Path(tmp) / "ds", {"train": frames}, size=(n, n))
        dt = time.perf_counter() - t
    return {"frames": frames, "seconds": round(dt, 2), "ms_per_frame": round(dt / frames * 1e3, 1)}


def run(frames: int, sizes: list[int]) -> dict:
    out = {"frames": frames, "cpus": os.cpu_count(), "cv2_threads": cv2.getNumThreads(),
           "platform": platform.platform(), "load_avg": os.getloadavg(), "results": {}}
    for n in sizes:
        size = (n, n)
        generate_scene(0, size)  # warm caches (coordinate grids, LUTs)
        seeds = range(1000, 1000 + frames)
        src = LunarSource(frames, size)
        out["results"][n] = {
            "generate_scene": _time(lambda s: generate_scene(s, size), seeds),
            "render_image": _time(lambda s: render_image(s, size), seeds),
            "LunarSource.feed": _time(lambda s: src.feed(s - 1000), seeds),
        }
        out["write_dataset"] = out.get("write_dataset", {})
        out["write_dataset"][n] = time_dataset(max(1, frames // 2), n)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--sizes", type=int, nargs="+", default=[320, 640])
    ap.add_argument("--cv2-threads", type=int, default=None,
                    help="cv2.setNumThreads before timing (default: OpenCV's choice)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.cv2_threads is not None:
        cv2.setNumThreads(args.cv2_threads)
    res = run(args.frames, args.sizes)
    if args.json:
        print(json.dumps(res, indent=1))
        return
    print(f"lunar scenes: {res['frames']} frames per size, {res['cpus']} CPUs, "
          f"cv2 threads {res['cv2_threads']}, load avg {tuple(round(x, 1) for x in res['load_avg'])}")
    print(f"{'size':>6} {'path':<18} {'median ms':>10} {'min ms':>8} {'cpu ms':>8}")
    for n, paths in res["results"].items():
        for name, r in paths.items():
            print(f"{n:>6} {name:<18} {r['median_ms']:>10.1f} {r['min_ms']:>8.1f} {r['cpu_median_ms']:>8.1f}")
    for n, r in res["write_dataset"].items():
        print(f"{n:>6} write_dataset: {r['frames']} frames in {r['seconds']} s = {r['ms_per_frame']} ms/frame "
              "(render + labels + PNG + YOLO + COCO)")


if __name__ == "__main__":
    main()
