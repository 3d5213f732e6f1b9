"""Partition of YOLOv8-seg exports: DPU subgraphs, mid fallbacks, MAC share, partition time.

For each variant (n, m) and attention (none, SE) of a SiLU YOLOv8-seg export
(``lsc.models.export.export_yolov8_seg``, cached under benchmarks/_work/), the front half
runs twice: the default passes (legalizing SiLU → HardSwish and SE → additive attention) and
``--no-legalize`` (semantics-preserving passes only); each result is partitioned for the
B4096 target. Printed per row: DPU / CPU subgraphs, transitions, CPU nodes by position,
share of MACs on the DPU, partition wall time, and whether the result is identical for a
shuffled (still topological) node order.

``--extra-fold-round`` runs one more fold-shapes + fold-constants round before the default
pipeline: at 64 px the exporter's dynamic C2f split otherwise leaves symbolic shapes that keep
attention-to-additive from rewriting the last SE block (from 160 px up the defaults suffice).

    .venv/bin/python benchmarks/bench_partition.py [--imgsz 320] [--variants n,m]
                                                  [--attention none,se] [--extra-fold-round]
                                                  [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import random
import time
from pathlib import Path

import onnx

from lsc.backends.dpu.target import load_target
from lsc.compiler.importer import import_model
from lsc.passes.base import PassContext, PassManager, build_pipeline
from lsc.passes.partition import partition
from lsc.passes.pipeline import DEFAULT_PASSES, select_passes

WORK = Path(__file__).resolve().parent / "_work"


def export(variant: str, attention: str | None, imgsz: int) -> Path:
    from lsc.models.export import export_yolov8_seg

    WORK.mkdir(parents=True, exist_ok=True)
    path = WORK / f"yolov8{variant}-seg-silu-{attention or 'none'}-{imgsz}.onnx"
    if not path.exists():
        export_yolov8_seg(path, variant=variant, imgsz=imgsz, act="silu", attention=attention)
    return path


def shuffled(model: onnx.ModelProto, seed: int) -> onnx.ModelProto:
    rnd = random.Random(seed)
    nodes = list(model.graph.node)
    produced = {o: i for i, n in enumerate(nodes) for o in n.output}
    deps = [{produced[x] for x in n.input if x in produced} for n in nodes]
    users: dict[int, list[int]] = {}
    for i, d in enumerate(deps):
        for j in d:
            users.setdefault(j, []).append(i)
    remaining = [len(d) for d in deps]
    ready = [i for i, r in enumerate(remaining) if r == 0]
    order = []
    while ready:
        i = ready.pop(rnd.randrange(len(ready)))
        order.append(nodes[i])
        for u in users.get(i, []):
            remaining[u] -= 1
            if remaining[u] == 0:
                ready.append(u)
    m = onnx.ModelProto()
    m.CopyFrom(model)
    del m.graph.node[:]
    m.graph.node.extend(order)
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--imgsz", type=int, default=320)
    ap.add_argument("--variants", default="n,m")
    ap.add_argument("--attention", default="none,se")
    ap.add_argument("--extra-fold-round", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    target = load_target()
    rows = []
    print(f"{'model':<28} {'pipeline':<12} {'DPU sg':>6} {'CPU sg':>6} {'trans':>5} {'head':>4} "
          f"{'mid':>4} {'tail':>4} {'DPU MACs':>9} {'part s':>7} {'order-indep':>11}")
    for variant in args.variants.split(","):
        for att in args.attention.split(","):
            attention = None if att == "none" else att
            path = export(variant, attention, args.imgsz)
            for mode in ("default", "no-legalize"):
                extra = ["remove-identity", "fold-shapes", "fold-constants"] if args.extra_fold_round else []
                names = (extra + list(DEFAULT_PASSES) if mode == "default"
                         else select_passes(None, [], False))
                model = PassManager(build_pipeline(names)).run(import_model(path).model, PassContext())
                t0 = time.perf_counter()
                res = partition(model, target)
                seconds = time.perf_counter() - t0
                same = res.to_json() == partition(shuffled(model, 1), target).to_json()
                s = res.to_json()["summary"]
                row = {"model": path.stem, "pipeline": mode, **s, "partition_seconds": round(seconds, 3),
                       "order_independent": same}
                rows.append(row)
                pos = s["cpu_nodes"]
                print(f"{path.stem:<28} {mode:<12} {s['dpu_subgraphs']:>6} {s['cpu_subgraphs']:>6} "
                      f"{s['transitions']:>5} {pos['head']:>4} {pos['mid']:>4} {pos['tail']:>4} "
                      f"{100 * s['dpu_macs'] / s['total_macs']:>8.4f}% {seconds:>7.2f} {str(same):>11}",
                      flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
