"""Front half of ``lsc compile`` on a YOLOv8m-seg-size model: import + semantics-preserving passes.

The model is ``export_yolov8_seg(variant='m', imgsz=640, dynamic=True)`` (cached under
benchmarks/_work/), so the graph carries the dynamic export's shape arithmetic
(Shape/Gather/Range/Expand/ConstantOfShape/Unsqueeze) and one BatchNormalization per conv.
Measured (wall clock and this process's CPU time, which a loaded machine inflates less):
import (load, check, pin 1x3x640x640, shape inference), then every pass through a
checking PassManager (per-pass seconds as the manager records them, which include the
shape inference the manager runs after a changing pass; the onnx.checker run after each
pass is in the front-half total), and the whole front half wall-clock. The issue requires the
whole front half under 10 s. ``--verify`` also compares all outputs in ORT on one
image-like input (not timed): shape/dtype, max |diff|, rel-L2, cosine, and how many elements
fall outside rtol 1e-4 / atol 1e-5 (on a deep random-init network, BN folding's float32
reassociation grows from ~3e-7 rel-L2 at the first conv to ~5e-5 at the head, so some
near-zero elements do; the strict check is the tests' job, on tiny models).

    .venv/bin/python benchmarks/bench_front_half.py [--variant m] [--imgsz 640] [--repeats 3]
                                                   [--verify] [--json out.json]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import time
from pathlib import Path

import onnx

from lsc.compiler.importer import import_model
from lsc.passes.base import PassContext, PassManager
from lsc.passes.canonicalize_activations import CanonicalizeActivations
from lsc.passes.constant_folding import FoldConstants
from lsc.passes.dead_code import EliminateDeadCode
from lsc.passes.fold_batchnorm import FoldBatchNorm
from lsc.passes.fold_shapes import FoldShapes
from lsc.passes.remove_identity import RemoveIdentity

WORK = Path(__file__).resolve().parent / "_work"
# the recommended order (fold-constants folds Shape/Size itself, so fold-shapes is optional)
PASSES = [FoldConstants, RemoveIdentity, FoldBatchNorm, CanonicalizeActivations, EliminateDeadCode]
SHAPE_OPS = ("Shape", "Gather", "Range", "Expand", "ConstantOfShape", "Unsqueeze")


def exported(variant: str, imgsz: int) -> tuple[Path, float]:
    path = WORK / f"yolov8{variant}-seg-{imgsz}-dyn.onnx"
    if path.exists():
        return path, 0.0
    from lsc.models.export import export_yolov8_seg

    t = time.perf_counter()
    export_yolov8_seg(str(path), variant, imgsz=imgsz, dynamic=True, seed=0)
    return path, time.perf_counter() - t


def front_half(path: Path, imgsz: int, passes) -> tuple[dict, onnx.ModelProto, onnx.ModelProto]:
    c0 = time.process_time()
    t0 = time.perf_counter()
    imp = import_model(path, {"images": (1, 3, imgsz, imgsz)})
    t_import = time.perf_counter() - t0
    original = onnx.ModelProto()
    original.CopyFrom(imp.model)
    t1 = time.perf_counter()
    pm = PassManager([cls() for cls in passes], check=True)
    model = pm.run(imp.model, PassContext())
    t_passes = time.perf_counter() - t1
    cpu = time.process_time() - c0
    return {
        "cpu_s": cpu,
        "import_s": t_import,
        "passes_s": t_passes,
        "front_half_s": t_import + t_passes,
        "per_pass": {r.name: {"seconds": r.seconds, "changes": r.changes,
                              "iterations": r.iterations} for r in pm.records},
    }, original, model


def verify(original: onnx.ModelProto, model: onnx.ModelProto) -> dict:
    """All outputs of both models on one image-like input (U[0,1), seeded), ORT opts off."""
    import numpy as np

    from lsc.ir.ort import make_session
    from lsc.passes.base import output_fidelity

    x = np.random.default_rng(0).uniform(0, 1, (1, 3) + tuple(
        d.dim_value for d in original.graph.input[0].type.tensor_type.shape.dim[2:])
    ).astype(np.float32)
    ref_s, new_s = make_session(original), make_session(model)
    names = [o.name for o in ref_s.get_outputs()]
    assert names == [o.name for o in new_s.get_outputs()], "graph outputs differ"
    ref = dict(zip(names, ref_s.run(names, {"images": x})))
    new = dict(zip(names, new_s.run(names, {"images": x})))
    fid = output_fidelity(ref, new)
    out = {}
    for n in names:
        r, c = ref[n], new[n]
        ok = r.shape == c.shape and r.dtype == c.dtype
        bad = int((np.abs(c - r) > 1e-5 + 1e-4 * np.abs(r)).sum()) if ok else r.size
        out[n] = {"same_shape_dtype": ok, "max_abs_diff": float(np.abs(c - r).max()),
                  "max_abs": float(np.abs(r).max()), "rel_l2": fid[n]["rel_l2"],
                  "cosine": fid[n]["cosine"], "within_rtol_atol": bad == 0,
                  "violations": bad, "size": int(r.size)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="m")
    ap.add_argument("--imgsz", type=int, default=640)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--verify", action="store_true")
    ap.add_argument("--with-fold-shapes", action="store_true",
                    help="run fold-shapes before fold-constants")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    WORK.mkdir(parents=True, exist_ok=True)
    path, t_export = exported(args.variant, args.imgsz)
    runs = []
    for _ in range(args.repeats):
        passes = ([FoldShapes] if args.with_fold_shapes else []) + PASSES
        stats, original, model = front_half(path, args.imgsz, passes)
        runs.append(stats)
    best = min(runs, key=lambda r: r["front_half_s"])
    before = collections.Counter(n.op_type for n in original.graph.node)
    after = collections.Counter(n.op_type for n in model.graph.node)
    result = {
        "model": path.name, "file_mb": round(path.stat().st_size / 2**20, 1),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
        "export_s": round(t_export, 2), "repeats": args.repeats,
        "best": best, "median_front_half_s": sorted(r["front_half_s"] for r in runs)[len(runs) // 2],
        "nodes_before": sum(before.values()), "nodes_after": sum(after.values()),
        "shape_ops_before": {k: before[k] for k in SHAPE_OPS if before[k]},
        "shape_ops_after": {k: after[k] for k in SHAPE_OPS if after[k]},
        "batchnorm_before": before["BatchNormalization"],
        "batchnorm_after": after["BatchNormalization"],
    }
    if args.verify:
        result["verify"] = verify(original, model)
    print(f"{result['model']} ({result['file_mb']} MB, {result['nodes_before']} → "
          f"{result['nodes_after']} nodes), {result['machine']}")
    print(f"  import            {best['import_s']:7.3f} s")
    for name, r in best["per_pass"].items():
        print(f"  {name:<26}{r['seconds']:7.3f} s  ({r['changes']} changes, "
              f"{r['iterations']} iterations)")
    print(f"  front half        {best['front_half_s']:7.3f} s  (best of {args.repeats}; "
          f"median {result['median_front_half_s']:.3f} s; required < 10 s); "
          f"CPU time {best['cpu_s']:.3f} s; load average {os.getloadavg()[0]:.1f}")
    print(f"  shape ops {result['shape_ops_before']} → {result['shape_ops_after']}; "
          f"BatchNormalization {result['batchnorm_before']} → {result['batchnorm_after']}")
    if args.verify:
        for name, v in result["verify"].items():
            print(f"  ORT {name}: shape/dtype equal {v['same_shape_dtype']}, max |diff| "
                  f"{v['max_abs_diff']:.3g} (max |out| {v['max_abs']:.3g}), rel-L2 "
                  f"{v['rel_l2']:.3g}, cosine {v['cosine']:.9f}, elementwise rtol 1e-4/atol 1e-5: "
                  f"{v['within_rtol_atol']} ({v['violations']} of {v['size']} elements outside)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
