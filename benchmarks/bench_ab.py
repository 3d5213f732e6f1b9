"""Compile option sets against each other on the lunar val and test splits, paired
(docs/calibration.md: every default of the quantizer is chosen on val and reported on test).

Each ``--arm NAME=FLAGS`` is one ``lsc compile`` of MODEL (FLAGS split like a shell line,
never evaluated; built-in synthetic calibration); the first arm is the baseline. Per split
(val and test of data seed 0; ``--val`` / ``--test`` frames) every quantized.onnx runs in
ONNX Runtime and is scored with ``lsc eval``'s post-processing (mask mAP50-95), with the
mean over images of the two outputs' relative L2 against the baseline's FP32
``optimized.onnx``, and for every other arm a paired bootstrap (1000 resamples over images,
the same resampled images for both arms) of its mAP minus the baseline's. Prints and writes
OUT/ab.json. Without ``--arm``, the comparison the quantizer's default was chosen on
(``DEFAULT_ARMS``; docs/calibration.md, "Choosing the default on val").

    nice -n 10 .venv/bin/python benchmarks/bench_ab.py --out benchmarks/_work/ab-exit \\
        --arm "own=--no-exit-positions" --arm "exit=--exit-positions" --val 300
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

import numpy as np

DEFAULT_MODEL = "examples/models/yolov8n_seg_lunar_trained_320.onnx"
DEFAULT_ARMS = ("exit=--no-reconstruct", "refine=--no-reconstruct --refine-positions",
                "recon=--reconstruct", "both=--reconstruct --refine-positions")


def split(name: str, count: int, size) -> tuple[list, list]:
    """(uint8 images, packed ground truth) of the lunar ``name`` split, data seed 0."""
    from lsc.compiler.evaluate import lunar_split

    return lunar_split(name, count, tuple(size), 0)[:2]


def score(dirs: dict[str, Path], name: str, count: int) -> dict:
    """One split's row: FP32 mAP, each arm's rel-L2 and mAP, and each non-baseline arm's
    paired-bootstrap 95 % interval of its mAP minus the first arm's."""
    from lsc.compiler.evaluate import MatchLists, _Packed, _PackedGts, _Scorer, _feed, bootstrap_weights
    from lsc.ir.ort import make_session

    base = next(iter(dirs))
    fp = make_session(str(dirs[base] / "optimized.onnx"))
    inp, outs = fp.get_inputs()[0].name, [o.name for o in fp.get_outputs()]
    images, gts = split(name, count, tuple(fp.get_inputs()[0].shape[2:]))
    scorer = _Scorer(inp, (outs[0], outs[1]), images, gts, keep=0)
    ref = [dict(zip(outs, fp.run(outs, _feed(inp, im)))) for im in images]
    it = iter(ref)
    row: dict = {"images": count, "fp32_map50_95": scorer.score(lambda _: next(it))[0]["map50_95"]}
    lists = {}
    for label, d in dirs.items():
        q = make_session(str(d / "quantized.onnx"))
        got = [dict(zip(outs, q.run(outs, _feed(inp, im)))) for im in images]
        rel = np.mean([np.mean([np.linalg.norm(g[o] - r[o]) / np.linalg.norm(r[o]) for o in outs[:2]])
                       for g, r in zip(got, ref)])
        preds = []
        for g in got:
            det = scorer._postprocessor(g[outs[0]], g[outs[1]])(g[outs[0]], g[outs[1]])
            preds.append(_Packed(det.boxes, det.scores, det.classes, det.masks))
        lists[label] = MatchLists(_PackedGts(gts), preds)
        row[label] = {"rel_l2": float(rel), "map50_95": lists[label].map(np.ones(count, np.int64))[0]}
    w = bootstrap_weights(count, 1000)
    b0 = lists[base].bootstrap(w)["map50_95"]
    for label in list(dirs)[1:]:
        diff = lists[label].bootstrap(w)["map50_95"] - b0
        row[label]["delta_map_ci95"] = [float(np.percentile(diff, 2.5)),
                                        float(np.percentile(diff, 97.5))]
    return row


def compile_arms(model: str, out: Path, arms: dict[str, list[str]]) -> tuple[dict, dict]:
    """({arm: its OUT folder}, {arm: compile seconds}); an existing folder is an error."""
    from lsc.cli import main as lsc

    dirs, secs = {}, {}
    for label, flags in arms.items():
        d = out / f"{label}.lsc"
        if d.exists():
            raise SystemExit(f"{d} exists: remove it or pick another --out")
        t0 = time.perf_counter()
        if lsc(["compile", model, "-o", str(d), *flags]) != 0:
            raise SystemExit(f"lsc compile {shlex.join(flags)} failed")
        dirs[label], secs[label] = d, round(time.perf_counter() - t0, 1)
    return dirs, secs


def parse_arm(text: str) -> tuple[str, list[str]]:
    name, sep, flags = text.partition("=")
    if not sep or not name.strip().isidentifier():
        raise SystemExit(f"--arm wants NAME=FLAGS with an identifier NAME, got {text!r}")
    return name.strip(), shlex.split(flags)


def run(model: str, out: Path, arms: dict[str, list[str]], val: int, test: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    dirs, secs = compile_arms(model, out, arms)
    res: dict = {"model": model, "arms": {k: shlex.join(v) for k, v in arms.items()},
                 "compile_seconds": secs}
    for name, count in (("val", val), ("test", test)):
        if count:
            res[name] = score(dirs, name, count)
            print(name, json.dumps(res[name]), flush=True)
    (out / "ab.json").write_text(json.dumps(res, indent=1))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=DEFAULT_MODEL)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/_work/ab"))
    ap.add_argument("--arm", action="append",
                    help="NAME=FLAGS (the first is the baseline); at least two (default: "
                         "DEFAULT_ARMS)")
    ap.add_argument("--val", type=int, default=300)
    ap.add_argument("--test", type=int, default=100)
    a = ap.parse_args()
    arms = dict(parse_arm(t) for t in (a.arm or DEFAULT_ARMS))
    if len(arms) < 2:
        raise SystemExit("give at least two distinct --arm NAME=FLAGS")
    run(a.model, a.out, arms, a.val, a.test)


if __name__ == "__main__":
    main()
