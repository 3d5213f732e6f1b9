"""Fault injection: injections per second of the fast engine (dataflow-aware resumption, the
snapshot path for instruction faults), of the snapshot path alone, and of a naive full re-run
per injection, on the same faults, with the same outcomes.

The checked-in trained model (examples/models/yolov8n_seg_lunar_trained_320.onnx) is compiled
with the default settings into benchmarks/_work/<stem>.lsc (reused; ``--out-dir`` takes any
compile output directory). A campaign plan of ``-n`` faults per storage class (seed 0,
storage strata, one frame) runs three times in this process, one thread: the fast engine
(``Engine``: data faults by ``FaultTarget.run_traced``, which executes only the layers the
corrupted data reaches and stops once nothing differs; instruction faults by the snapshot
path), the snapshot path alone (``Engine(dataflow=False)``: restore the nearest of
``--snapshots`` golden layer-boundary snapshots, stop at a boundary where the state re-joins
the golden run) and the naive one (every fault a whole frame from its input). Every fault
must get the naive outcome, and every SDC the naive run's outputs bit for bit. Reported:
faults/s of each (wall and CPU time, process_time, which other processes on a shared
machine do not inflate), instructions simulated per fault, per outcome and per storage, and
where the fast engine's time goes.

    .venv/bin/python benchmarks/bench_inject.py [-n 40] [--snapshots 24] [--out-dir DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

if __name__ == "__main__":                 # BLAS threads must be fixed before numpy loads
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lsc.inject.campaign import Config, open_target, sha256_of  # noqa: E402
from lsc.inject.engine import Engine  # noqa: E402
from lsc.inject.faults import build_strata, campaign_key, plan  # noqa: E402
from lsc.ir.bits import same_bit_maps  # noqa: E402

WORK = ROOT / "benchmarks" / "_work"
MODEL = ROOT / "examples" / "models" / "yolov8n_seg_lunar_trained_320.onnx"


def compiled(model: Path) -> Path:
    out = WORK / f"{model.stem}.lsc"
    if not all((out / f).exists() for f in ("model.xmodel", "report.json")):
        subprocess.run([sys.executable, "-m", "lsc.cli", "compile", str(model), "-o", str(out)], cwd=ROOT,
                       check=True)
    return out


class Timer:
    """Accumulated wall seconds of wrapped callables."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, fn):
        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.seconds[name] += time.perf_counter() - t
        return timed


def _engine(target, u, frames, config, timer: Timer | None, dataflow: bool = True) -> tuple[Engine, float, dict]:
    """An engine with frame 0's golden run done (timed apart: once per frame, not per fault);
    the outputs of every run it classifies are kept (fault id → outputs) for the SDC check."""
    eng = Engine(target, u, frames, config.thresholds, config.snapshots, dataflow=dataflow)
    t = time.perf_counter()
    eng.golden(0)
    golden = time.perf_counter() - t
    outputs: dict[int, dict] = {}
    classify = eng._classify

    def keep(g, fault, run):
        outputs[fault.id] = run.outputs
        return classify(g, fault, run)
    eng._classify = keep
    if timer is not None:
        timer.seconds.clear()
        eng.judge.sdc = timer.wrap("post-processing + matching", eng.judge.sdc)
    return eng, golden, outputs


def _campaign(eng: Engine, faults, naive: bool) -> tuple[list, float, float]:
    w, c = time.perf_counter(), time.process_time()
    results = [eng.run(f, naive=naive) for f in faults]
    return results, time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=40, help="faults per storage class")
    ap.add_argument("--snapshots", type=int, default=24)
    ap.add_argument("--out-dir", type=Path, default=None)
    args = ap.parse_args()
    out = args.out_dir or compiled(MODEL)
    config = Config(frames=1, n=args.n, snapshots=args.snapshots)
    target, u, frames = open_target(out, config)
    strata, members = build_strata(u, config.strata, tuple(target.storages), config.sizes())
    faults = plan(u, strata, members, campaign_key(sha256_of(out), 1, 0, config.strata, config.fault_model,
                                                   tuple(target.storages)), 1)
    timer = Timer()
    target.run_traced = timer.wrap("dataflow execution (run_traced)", target.run_traced)
    target.execute = timer.wrap("snapshot-path execution (execute)", target.execute)
    target.cycles = timer.wrap("cycle model of corrupted programs", target.cycles)
    t = time.perf_counter()
    target.sim.dataflow() if hasattr(target, "sim") else None
    build = time.perf_counter() - t
    runs = {}
    for name, naive, flow in (("fast", False, True), ("snapshots only", False, False), ("naive", True, False)):
        eng, golden, outs = _engine(target, u, frames, config, timer if name == "fast" else None, flow)
        res, wall, cpu = _campaign(eng, faults, naive)
        runs[name] = (eng, golden, outs, res, wall, cpu, dict(timer.seconds) if name == "fast" else None)
    n = len(faults)
    fast, slow = runs["fast"][3], runs["naive"][3]
    print(f"{out} ({n} faults, {args.n} per storage class, {config.snapshots} snapshots, 1 thread)")
    for name, (_, golden, _, res, wall, cpu, _) in runs.items():
        print(f"{name:15s}: {n / wall:7.1f} faults/s wall, {n / cpu:7.1f} faults/s CPU")
    nw, nc = runs["naive"][4], runs["naive"][5]
    for name in ("fast", "snapshots only"):
        print(f"speed-up of {name} over naive: {nw / runs[name][4]:.1f}x wall, {nc / runs[name][5]:.1f}x CPU")
    for name in ("fast", "snapshots only"):
        res, outs = runs[name][3], runs[name][2]
        same = sum(a.outcome == b.outcome for a, b in zip(res, slow))
        sdc = [f.id for f, b in zip(faults, slow) if b.outcome.value.endswith("sdc")]
        same_out = sum(same_bit_maps(outs[i], runs["naive"][2][i]) for i in sdc)
        print(f"{name}: same outcome as naive for {same}/{n} faults; SDC outputs bit-identical "
              f"for {same_out}/{len(sdc)}")
    steps = lambda rs: sum(r.steps for r in rs) / len(rs)  # noqa: E731
    print(f"instructions simulated per fault: fast {steps(fast):.0f}, snapshots only "
          f"{steps(runs['snapshots only'][3]):.0f}, naive {steps(slow):.0f} (program {target.n_steps}); "
          f"early stops {sum(r.converged is not None for r in fast)}")
    _by_outcome(fast)
    by = defaultdict(lambda: [0, 0])
    for f, a, b in zip(faults, fast, slow):
        by[f.storage][0] += a.steps
        by[f.storage][1] += b.steps
    print("per storage (instructions simulated fast / naive):")
    for s, (a, b) in sorted(by.items()):
        print(f"  {s:6s} {a / max(b, 1):6.3f}")
    print(f"dataflow units and atoms built once per worker: {build:.2f} s; golden run with "
          f"{len(runs['fast'][0].bounds)} snapshots and the dataflow record, once per frame and worker: "
          f"{runs['fast'][1]:.2f} s")
    fw, split = runs["fast"][4], runs["fast"][6]
    print("fast engine time (wall s):")
    for k, v in sorted(split.items(), key=lambda kv: -kv[1]):
        print(f"  {k:40s} {v:8.2f}  ({100 * v / fw:5.1f}%)")


def _by_outcome(fast) -> None:
    total = sum(r.steps for r in fast) or 1
    print("fast engine, instructions simulated by outcome (share of all, mean per fault, early stops):")
    for o in sorted({r.outcome for r in fast}, key=lambda o: o.value):
        rs = [r for r in fast if r.outcome is o]
        print(f"  {o.value:14s} {len(rs):5d} faults  {100 * sum(r.steps for r in rs) / total:5.1f}%  "
              f"{sum(r.steps for r in rs) / len(rs):6.0f}  {sum(r.converged is not None for r in rs)}")


if __name__ == "__main__":
    main()
