"""Calibration cost: lsc.calib.quantize vs onnxruntime.quantization.quantize_static.

Same model, same calibration images, same machine, each run in a fresh subprocess that
reports its wall time, CPU time (all its threads, ORT's spinning workers included) and peak
RSS (VmHWM), one after the other in this run:

- ``ort``: quantize_static, QDQ, MinMax, per-tensor, symmetric int8 (its defaults otherwise);
- ``lsc-matched``: lsc with the same work: K images, one statistics pass, no selection
  scoring, no bias correction, no equalization (``--calib-method random`` over a pool of K);
- ``lsc-default``: lsc as ``lsc compile`` runs it: DEFAULT_CALIB_METHOD (k-center) selection
  over the pool, MinMSE, bias
  correction (with its held-out guard), equalization auto, evaluation on 8 candidates.

``--sizes`` repeats lsc-matched and lsc-default at several K for the flatness of peak RSS.
``--baseline-src DIR`` also runs lsc-matched from another source tree (a checkout of the
code before a change, first on PYTHONPATH) in the same run, as ``lsc-matched-baseline``,
and says whether the two quantized models are byte-identical.
Also prints the INT8-vs-FP32 output error (mean relative L2) of each quantized model on
held-out images. Images are synthetic lunar scenes written as PNG files.

    python benchmarks/bench_calibration.py --variant m --imgsz 640 --k 64 --sizes 16,64,256
    python benchmarks/bench_calibration.py --variant n --imgsz 320 --k 32 --sizes 16,32,64   # quick

``--full-compile``: the whole ``lsc compile`` against quantize_static instead (issue 13,
item 9), on the model a user brings (``--act silu``: the SiLU export, BN folded as an
exporter fuses it), side by side in one run, each a fresh subprocess:

- ``ort``: quantize_static as above, on the same model and the same K images;
- ``compile-nobc``: ``lsc compile MODEL --calib IMAGES --calib-size K --no-bias-correction``
  (everything else default but ``--no-reconstruct``: issue 13 item 9 measures the compile
  without the reconstruction, whose own cost is reported per model);
- ``compile-bc``: the same with the default bias correction;
- with ``--baseline-src DIR``: ``compile-nobc`` again from that source tree, as
  ``compile-nobc-baseline`` (before/after a change in the same run).

Each compile row also carries report.json's ``stage_seconds`` and the passes' own times
(``passes[].seconds`` + ``fidelity_seconds``), so the table says which stage dominates.

    python benchmarks/bench_calibration.py --full-compile --variant m --imgsz 640 --k 64
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path


def _peak_rss_mb() -> float:
    """This process's peak RSS. VmHWM belongs to the process image, so unlike ru_maxrss
    (which Linux carries across exec from the forking parent) it is this child's own."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child(args) -> None:
    import onnx

    from lsc.calib.sources import FolderSource
    work = Path(args.work)
    model_path = work / "model.onnx"
    compiling = args.child.startswith("compile-")   # lsc compile loads the model itself
    model = None if compiling else onnx.load(str(model_path))
    src = None if compiling else FolderSource(work / "images", model, pool=args.k)
    t0, c0 = time.perf_counter(), time.process_time()
    extra: dict = {}
    if compiling:
        out, extra = _compile_child(args, work)
    elif args.child == "ort":
        from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod,
                                              QuantFormat, QuantType, quantize_static)

        class Reader(CalibrationDataReader):
            def __init__(self):
                self.it = (f for _, f in src.iter_feeds())

            def get_next(self):
                return next(self.it, None)

        out = work / f"ort_k{args.k}.onnx"
        quantize_static(str(model_path), str(out), Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=False, activation_type=QuantType.QInt8,
                        weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
                        extra_options={"ActivationSymmetric": True, "WeightSymmetric": True})
    else:
        from lsc.calib.quantize import QuantConfig, quantize
        dpu = set(json.loads((work / "dpu_nodes.json").read_text()))
        if args.child == "lsc-matched":
            cfg = QuantConfig(size=args.k, method="random", bias_correction=False,
                              equalization="off", eval_samples=0)
        else:
            from lsc.compiler.driver import DEFAULT_CALIB_METHOD
            cfg = QuantConfig(size=args.k, method=DEFAULT_CALIB_METHOD)
        res = quantize(model, dpu, src, cfg)
        out = work / f"{args.label or args.child}_k{args.k}.onnx"
        onnx.save(res.model, str(out))
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    rss_mb = _peak_rss_mb()
    print(json.dumps({"run": args.label or args.child, "k": args.k, "seconds": round(seconds, 2),
                      "cpu_seconds": round(cpu, 2), "peak_rss_mb": round(rss_mb, 1),
                      "model": str(out), **extra}))


COMPILE_FLAGS = {"compile-nobc": ["--no-bias-correction", "--no-reconstruct"],
                 "compile-bc": ["--no-reconstruct"]}


def _compile_child(args, work: Path) -> tuple[Path, dict]:
    """``lsc compile`` through its CLI entry in this (fresh) process → quantized.onnx and
    report.json's stage and pass times."""
    import shutil

    from lsc.cli import main
    out_dir = work / f"{args.label or args.child}_k{args.k}.lsc"
    shutil.rmtree(out_dir, ignore_errors=True)
    argv = ["compile", str(work / "model.onnx"), "-o", str(out_dir),
            "--calib", str(work / "images"),
            "--calib-size", str(args.k), "-q", *COMPILE_FLAGS[args.child]]
    rc = main(argv)
    if rc:
        raise SystemExit(f"lsc {' '.join(argv)} exited {rc}")
    report = json.loads((out_dir / "report.json").read_text())
    passes = {}
    for r in report["passes"]:
        t = r["seconds"] + r.get("fidelity_seconds", 0.0)
        passes[r["name"]] = round(passes.get(r["name"], 0.0) + t, 2)
    return out_dir / "quantized.onnx", {"stage_seconds": report["stage_seconds"],
                                        "pass_seconds": passes}


def _prepare(args, work: Path) -> None:
    import cv2
    import onnx

    from lsc.backends.dpu.target import load_target
    from lsc.data.lunar import LunarSource
    from lsc.models.export import export_yolov8_seg
    from lsc.passes.partition import dpu_nodes, partition

    model_path = work / "model.onnx"
    if not model_path.exists():
        export_yolov8_seg(model_path, args.variant, imgsz=args.imgsz, act=args.act,
                          fold_bn=True, seed=0)
    if not args.full_compile:
        model = onnx.shape_inference.infer_shapes(onnx.load(str(model_path)))
        dpu = sorted(dpu_nodes(partition(model, load_target())))
        (work / "dpu_nodes.json").write_text(json.dumps(dpu))
    # --full-compile: exactly the K images quantize_static reads (lsc compile takes the folder)
    n = (args.k if args.full_compile else max([args.k] + args.sizes)) + args.held_out
    img_dir = work / "images"
    img_dir.mkdir(exist_ok=True)
    held_dir = work / "held_out"
    held_dir.mkdir(exist_ok=True)
    have = len(list(img_dir.glob("*.png")))
    if have != n - args.held_out if args.full_compile else have < n - args.held_out:
        for f in list(img_dir.glob("*.png")) + list(held_dir.glob("*.png")):
            f.unlink()
        src = LunarSource(n, size=(args.imgsz, args.imgsz), seed=11)
        for i in range(n):
            d = held_dir if i >= n - args.held_out else img_dir
            cv2.imwrite(str(d / f"{i:05d}.png"), src.image(i)[:, :, ::-1])


def _run(work: Path, child: str, k: int, src: str | None = None) -> dict:
    label = f"{child}-baseline" if src else child
    cmd = [sys.executable, __file__, "--child", child, "--k", str(k), "--work", str(work),
           "--label", label]
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(src).resolve())]
                                            + [p for p in [env.get("PYTHONPATH")] if p])
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode:
        raise SystemExit(f"{label} K={k} failed:\n{out.stderr[-3000:]}")
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"  {label:21s} K={k:4d}  {rec['seconds']:8.1f} s  {rec['cpu_seconds']:8.1f} s CPU"
          f"  {rec['peak_rss_mb']:8.0f} MB", flush=True)
    return rec


def _errors(work: Path, records: list[dict]) -> dict:
    import numpy as np
    import onnx

    from lsc.calib.sources import FolderSource
    from lsc.ir.ort import make_session
    model = onnx.load(str(work / "model.onnx"))
    feeds = [f for _, f in FolderSource(work / "held_out", model).iter_feeds()]
    ref = make_session(model, threads=os.cpu_count())
    refs = [ref.run(None, f) for f in feeds]
    errs = {}
    for r in records:
        sess = make_session(onnx.load(r["model"]), threads=os.cpu_count())
        e = [float(np.linalg.norm(b - a) / np.linalg.norm(a))
             for f, ra in zip(feeds, refs) for a, b in zip(ra, sess.run(None, f))]
        errs[f"{r['run']}_k{r['k']}"] = round(float(np.mean(e)), 5)
    return errs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="m")
    ap.add_argument("--imgsz", type=int, default=640)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--sizes", default="16,64,256")
    ap.add_argument("--held-out", type=int, default=4)
    ap.add_argument("--work", default=None)
    ap.add_argument("--child", default=None)
    ap.add_argument("--label", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--baseline-src", default=None,
                    help="also run lsc-matched from this source tree (before/after, same run)")
    ap.add_argument("--skip-default", action="store_true", help="only the matched comparison")
    ap.add_argument("--flat-runs", default="lsc-matched,lsc-default",
                    help="which lsc runs repeat at every --sizes K")
    ap.add_argument("--full-compile", action="store_true",
                    help="whole `lsc compile` (no BC / default BC) vs quantize_static")
    ap.add_argument("--act", default=None,
                    help="the export's activation (default: silu with --full-compile, else hardswish)")
    args = ap.parse_args()
    if args.child:
        return _child(args)
    args.act = args.act or ("silu" if args.full_compile else "hardswish")
    args.sizes = [int(s) for s in args.sizes.split(",") if s]
    kind = "compile" if args.full_compile else "calib"
    work = Path(args.work or f"/tmp/lsc_bench_{kind}_{args.variant}{args.imgsz}_{args.act}")
    work.mkdir(parents=True, exist_ok=True)
    print(f"YOLOv8{args.variant}-seg ({args.act}) at {args.imgsz}, workdir {work}, "
          f"{os.cpu_count()} cores")
    _prepare(args, work)
    if args.full_compile:
        return _full_compile(args, work)
    recs = [_run(work, "ort", args.k), _run(work, "lsc-matched", args.k)]
    if args.baseline_src:
        recs.append(_run(work, "lsc-matched", args.k, args.baseline_src))
    if not args.skip_default:
        recs.append(_run(work, "lsc-default", args.k))
    flat = {}
    for child in [c for c in args.flat_runs.split(",")
                  if c and not (args.skip_default and c == "lsc-default")]:
        flat[child] = {}
        for k in args.sizes:
            r = next((r for r in recs if r["run"] == child and r["k"] == k), None) or _run(work, child, k)
            if r not in recs:
                recs.append(r)
            flat[child][k] = r["peak_rss_mb"]
    ort_r = recs[0]
    summary = {"model": f"yolov8{args.variant}-seg@{args.imgsz}", "cores": os.cpu_count(), "k": args.k,
               "runs": recs, "held_out_error": _errors(work, recs)}
    for r in recs[1:]:
        if r["k"] == args.k:
            summary[f"{r['run']}_time_ratio"] = round(r["seconds"] / ort_r["seconds"], 3)
            summary[f"{r['run']}_cpu_ratio"] = round(r["cpu_seconds"] / ort_r["cpu_seconds"], 3)
            summary[f"{r['run']}_rss_ratio"] = round(r["peak_rss_mb"] / ort_r["peak_rss_mb"], 3)
    base = next((r for r in recs if r["run"] == "lsc-matched-baseline"), None)
    if base:
        ours = next(r for r in recs if r["run"] == "lsc-matched" and r["k"] == args.k)
        summary["lsc-matched_identical_to_baseline"] = (Path(base["model"]).read_bytes()
                                                        == Path(ours["model"]).read_bytes())
    summary["rss_flatness"] = {c: {"by_k": v, "max_over_min": round(max(v.values()) / min(v.values()), 3)}
                               for c, v in flat.items()}
    (work / "results.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))


def _full_compile(args, work: Path) -> None:
    """quantize_static, lsc compile --no-bias-correction, lsc compile (default BC): one after
    the other, fresh processes, same model and K images; ratios against quantize_static."""
    recs = [_run(work, "ort", args.k)] + [_run(work, c, args.k) for c in COMPILE_FLAGS]
    if args.baseline_src:     # the code before a change, same run: compile-nobc-baseline
        recs.append(_run(work, "compile-nobc", args.k, args.baseline_src))
    ort_r = recs[0]
    summary = {"model": f"yolov8{args.variant}-seg@{args.imgsz} ({args.act})",
               "cores": os.cpu_count(), "k": args.k, "images": "synthetic lunar PNGs",
               "runs": recs}
    for r in recs[1:]:
        summary[f"{r['run']}_ratios"] = {
            "wall": round(r["seconds"] / ort_r["seconds"], 3),
            "cpu": round(r["cpu_seconds"] / ort_r["cpu_seconds"], 3),
            "peak_rss": round(r["peak_rss_mb"] / ort_r["peak_rss_mb"], 3)}
        print(f"  {r['run']}: stages {r['stage_seconds']}\n    passes {r['pass_seconds']}")
    base = next((r for r in recs if r["run"] == "compile-nobc-baseline"), None)
    if base:
        ours = next(r for r in recs if r["run"] == "compile-nobc")
        a, b = Path(base["model"]).parent, Path(ours["model"]).parent
        summary["compile-nobc_identical_to_baseline"] = {
            f: (a / f).read_bytes() == (b / f).read_bytes()
            for f in ("optimized.onnx", "quantized.onnx", "model.xmodel")}
    # vs the FP32 source (for lsc: the SiLU→HardSwish rewrite and INT8 together)
    summary["held_out_error"] = _errors(work, recs)
    (work / "results_full_compile.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()
