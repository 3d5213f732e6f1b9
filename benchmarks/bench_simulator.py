"""DPU simulator vs ONNX Runtime on the same quantized.onnx, side by side in one run.

Models (default): YOLOv8n-seg 640 (benchmarks/_work/yolov8n-seg-silu-none-640.onnx; its
SiLU becomes HardSwish in the default passes) and the checked-in 320² trained model
(examples/models/yolov8n_seg_lunar_trained_320.onnx), each compiled by ``lsc compile`` with
the default passes and settings (hardware arithmetic) into ``benchmarks/_work/<stem>.lsc``;
an existing compile there is reused unless ``--recompile`` (``--out-dir`` takes any lsc output
directory instead). Per model, on one seeded input: the simulator (model.xmodel, ONNX
Runtime's integer GEMM engine) and ORT (quantized.onnx, CPU EP, graph optimizations off as
the reference backend runs it), one thread each, ``--repeat`` alternating rounds after one
warm-up; medians of wall time and of CPU time (process_time, immune to other processes on a
shared machine) and the median of the per-round ratios. Also: the numpy engine gives the
same outputs, the exact share against ORT, and resuming from a mid-run snapshot (steps run
and time against a full run).

    .venv/bin/python benchmarks/bench_simulator.py [--repeat 7] [--reference] [--recompile] [--out-dir DIR ...]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

if __name__ == "__main__":                 # BLAS threads must be fixed before numpy loads
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import onnx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lsc.backends.dpu.backend import XmodelCompiler  # noqa: E402
from lsc.backends.dpu.container import read  # noqa: E402
from lsc.backends.dpu.simulator import Simulator  # noqa: E402
from lsc.ir.ort import make_session  # noqa: E402

WORK = ROOT / "benchmarks" / "_work"
MODELS = [WORK / "yolov8n-seg-silu-none-640.onnx", ROOT / "examples" / "models" / "yolov8n_seg_lunar_trained_320.onnx"]


def compiled(model: Path, recompile: bool) -> Path:
    out = WORK / f"{model.stem}.lsc"
    if recompile or not all((out / f).exists() for f in ("model.xmodel", "quantized.onnx", "report.json")):
        subprocess.run([sys.executable, "-m", "lsc.cli", "compile", str(model), "-o", str(out)], cwd=ROOT,
                       check=True)
    return out


def _paired(fa, fb, repeat: int) -> dict:
    """Alternating rounds a, b (same machine load for both): medians of wall and CPU seconds and
    of the per-round ratios."""
    fa(), fb()
    rows = []
    for _ in range(repeat):
        r = []
        for f in (fa, fb):
            w, c = time.perf_counter(), time.process_time()
            f()
            r += [time.perf_counter() - w, time.process_time() - c]
        rows.append(r)
    med = [statistics.median(col) for col in zip(*rows)]
    return {"sim_wall": med[0], "sim_cpu": med[1], "ort_wall": med[2], "ort_cpu": med[3],
            "ratio_wall": statistics.median(r[0] / r[2] for r in rows),
            "ratio_cpu": statistics.median(r[1] / r[3] for r in rows)}


def bench(out: Path, repeat: int, reference: bool = False) -> None:
    q = onnx.load(str(out / "quantized.onnx"))
    if reference:                          # the same quantized.onnx in the reference arithmetic
        xm = read(XmodelCompiler().compile(q, cfg={"rounding": "even", "hardswish": "exact"})[0])
    else:
        xm = read((out / "model.xmodel").read_bytes())
    sim = Simulator(xm)
    sess = make_session(q, threads=1)
    names = [o.name for o in sess.get_outputs()]
    inp = xm.iomap["inputs"][0]
    feeds = {inp["name"]: np.random.default_rng(0).random(inp["shape"], dtype=np.float32)}
    m = _paired(lambda: sim.run(feeds), lambda: sess.run(names, feeds), repeat)
    got, ref = sim.run(feeds), dict(zip(names, sess.run(names, feeds)))
    alt = Simulator(xm, gemm="numpy").run(feeds)
    same = all(np.array_equal(got[n], alt[n]) for n in names)
    exact = ", ".join(f"{n} {float((got[n] == ref[n]).mean()):.4f}" for n in names)
    mid = sorted(sim.subgraph_of)[len(sim.subgraph_of) // 2]
    full = sim.execute(feeds, snapshot_at=[mid])
    t = time.process_time()
    res = sim.resume(full.snapshots[mid])
    t_res = time.process_time() - t
    assert all(np.array_equal(res.outputs[n], got[n]) for n in names)
    print(f"{out.name} ({xm.meta.get('rounding', '?')} rounding, {xm.meta.get('hardswish', '?')} hard-swish, "
          f"{len(xm.instrs)} instructions), "
          f"{os.environ['OPENBLAS_NUM_THREADS']} thread each side, median of {repeat} alternating rounds:")
    print(f"  simulator {m['sim_wall'] * 1e3:.0f} ms wall / {m['sim_cpu'] * 1e3:.0f} ms CPU, "
          f"ORT {m['ort_wall'] * 1e3:.0f} ms wall / {m['ort_cpu'] * 1e3:.0f} ms CPU; "
          f"sim/ORT {m['ratio_wall']:.2f}x wall, {m['ratio_cpu']:.2f}x CPU")
    print(f"  numpy GEMM engine identical: {same}; exact share vs ORT: {exact}")
    print(f"  resume from step {mid}: {res.steps} of {full.steps} steps, "
          f"{t_res * 1e3:.0f} ms CPU ({t_res / m['sim_cpu']:.2f} of a full run), outputs bit-identical")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--recompile", action="store_true", help="compile the default models again")
    ap.add_argument("--out-dir", type=Path, action="append", help="lsc output directory (repeatable)")
    ap.add_argument("--reference", action="store_true",
                    help="also the reference arithmetic (half to even, exact hard-swish) on the same quantized.onnx")
    args = ap.parse_args(argv)
    for out in args.out_dir or [compiled(m, args.recompile) for m in MODELS]:
        bench(out, args.repeat)
        if args.reference:
            bench(out, args.repeat, reference=True)


if __name__ == "__main__":
    main()
