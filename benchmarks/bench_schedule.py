"""The DPU cycle model on real models (issue 14): serial vs overlapped schedule, B4096 vs B1024,
cycles and utilization per layer kind, and the overlapped program's outputs against the serial
one's (bit-identical).

    python benchmarks/bench_schedule.py OUT_DIR [OUT_DIR ...] [--no-identity]

Each OUT_DIR is an ``lsc compile`` output directory (its ``quantized.onnx`` is recompiled by
``XmodelCompiler`` for each target and schedule; calibration is not repeated). Figures go to
benchmarks/RESULTS.md ("DPU schedule and cycle model").
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import onnx

from lsc.backends.dpu import container
from lsc.backends.dpu.arch import arch_from_data
from lsc.backends.dpu.backend import XmodelCompiler
from lsc.backends.dpu.simulator import Simulator
from lsc.backends.dpu.target import load_target

TARGETS = ("dpuczdx8g-isa1-b4096", "dpuczdx8g-isa1-b1024")
SCHEDULES = ("serial", "overlapped")


def compile_one(q: onnx.ModelProto, target: str, schedule: str):
    t = load_target(target)
    arch = arch_from_data(t.data, t.name)
    t0 = time.perf_counter()
    blob, rep = XmodelCompiler(arch, t).compile(q, None, {"schedule": schedule})
    t1 = time.perf_counter()
    xm = container.read(blob)                     # decode, operand and hazard checks
    return arch, xm, rep, t1 - t0, time.perf_counter() - t1


def kind_rows(xm, rep, arch) -> list[tuple]:
    kinds = {la["id"]: la["kind"] for sg in xm.subgraphs for la in sg.get("layers", [])}
    agg: dict = defaultdict(lambda: defaultdict(int))
    for la in rep["estimated_latency"]["per_layer"]:
        a = agg[kinds[la["layer"]]]
        a["layers"] += 1
        a["cycles"] += la["cycles"]
        a["macs"] += la["macs"]
        for e, c in la["engine_cycles"].items():
            a[e] += c
    total = rep["estimated_latency"]["total_cycles"]
    conv_peak = arch.pixel_parallel * arch.icp * arch.ocp
    rows = []
    for k, a in sorted(agg.items(), key=lambda kv: -kv[1]["cycles"]):
        eng, peak = ("CONV", conv_peak) if k in ("conv", "deconv") else ("MISC", arch.misc_pixel_parallel * arch.icp)
        eff = a["macs"] / (a[eng] * peak) if a["macs"] and a[eng] else 0.0
        util = a["macs"] / (a["cycles"] * conv_peak) if a["macs"] and a["cycles"] else 0.0
        rows.append((k, a["layers"], a["cycles"], a["cycles"] / total, a["macs"], a["CONV"], a["MISC"],
                     a["LOAD"] + a["SAVE"], eff, util))
    return rows


def identical(q: onnx.ModelProto) -> bool:
    outs = []
    for schedule in SCHEDULES:
        _, xm, _, _, _ = compile_one(q, TARGETS[0], schedule)
        inp = xm.iomap["inputs"][0]
        x = np.random.default_rng(0).random(inp["shape"], dtype=np.float32)
        outs.append(Simulator(xm).run({inp["name"]: x}))
    return all(np.array_equal(outs[0][k], outs[1][k]) for k in outs[0])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dirs", nargs="+", type=Path)
    ap.add_argument("--no-identity", action="store_true", help="skip the simulator runs")
    args = ap.parse_args(argv)
    for d in args.out_dirs:
        q = onnx.load(str(d / "quantized.onnx"))
        for target in TARGETS:
            for schedule in SCHEDULES:
                arch, xm, rep, tc, tr = compile_one(q, target, schedule)
                e = rep["estimated_latency"]
                macs = sum(la["macs"] for la in e["per_layer"])
                util = macs / (e["total_cycles"] * arch.pixel_parallel * arch.icp * arch.ocp)
                print(f"{d.name} {target} {schedule}: {rep['instruction_count']} instructions, "
                      f"{e['total_cycles']} cycles = {e['latency_ms']:.3f} ms at {e['clock_mhz']} MHz / "
                      f"{e['ddr_gbps']} GB/s; sum of durations {e['serial_cycles']}; busy {e['engine_cycles']}; "
                      f"{macs / 1e9:.3f} GMAC, {util:.3f} of the conv peak; compile {tc:.2f} s, "
                      f"load + hazard check {tr:.2f} s", flush=True)
                if schedule == "overlapped":
                    print("| kind | layers | cycles | share | MACs | CONV busy | MISC busy | DDR busy "
                          "| engine efficiency | of conv peak |")
                    print("|---|---|---|---|---|---|---|---|---|---|")
                    for r in kind_rows(xm, rep, arch):
                        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.1%} | {r[4] / 1e6:.1f} M | {r[5]} | {r[6]} "
                              f"| {r[7]} | {r[8]:.3f} | {r[9]:.3f} |")
        if not args.no_identity:
            print(f"{d.name}: overlapped outputs bit-identical to serial: {identical(q)}", flush=True)


if __name__ == "__main__":
    main()
