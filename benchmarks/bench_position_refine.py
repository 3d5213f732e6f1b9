"""Output-aware fix positions (``lsc compile --refine-positions``) against the default, on the
lunar val and test splits (docs/calibration.md, "Output-aware fix positions").

Compiles MODEL twice with ``lsc compile`` (defaults, then ``--refine-positions``; built-in
synthetic calibration), then per split (val 50, test 100 frames, data seed 0; ``--val`` /
``--test``) scores each quantized.onnx in ONNX Runtime: rel-L2 = mean over images of the mean
of the two outputs' relative L2 against the FP32 ``optimized.onnx``; mask mAP50-95 with
``lsc eval``'s post-processing; and a paired bootstrap (1000 resamples over images, the same
resampled images for both) of the refined − default mAP. Prints and writes OUT/refine.json.

    nice -n 10 .venv/bin/python benchmarks/bench_position_refine.py --out benchmarks/_work/refine
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _split(name: str, count: int, size) -> tuple[list, list]:
    from lsc.compiler.evaluate import _Packed
    from lsc.data.lunar import generate_scene, scene_spec

    images, gts = [], []
    for i in range(count):
        seed, _, params = scene_spec(0, name, i)
        sc = generate_scene(seed, size, params)
        images.append(sc.image)
        gts.append(_Packed(sc.boxes, np.ones(len(sc.classes)), sc.classes, sc.masks))
    return images, gts


def _score(dirs: dict[str, Path], name: str, count: int) -> dict:
    from lsc.compiler.evaluate import MatchLists, _Packed, _PackedGts, _Scorer, _feed, bootstrap_weights
    from lsc.ir.ort import make_session

    fp = make_session(str(dirs["default"] / "optimized.onnx"))
    inp, outs = fp.get_inputs()[0].name, [o.name for o in fp.get_outputs()]
    images, gts = _split(name, count, tuple(fp.get_inputs()[0].shape[2:]))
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
    diff = lists["refined"].bootstrap(w)["map50_95"] - lists["default"].bootstrap(w)["map50_95"]
    row["delta_map_ci95"] = [float(np.percentile(diff, 2.5)), float(np.percentile(diff, 97.5))]
    return row


def main() -> None:
    from lsc.cli import main as lsc

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="examples/models/yolov8n_seg_lunar_trained_320.onnx")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/_work/refine"))
    ap.add_argument("--val", type=int, default=50)
    ap.add_argument("--test", type=int, default=100)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    dirs = {"default": a.out / "default.lsc", "refined": a.out / "refined.lsc"}
    res: dict = {"model": a.model, "compile_seconds": {}}
    for label, flag in (("default", "--no-refine-positions"), ("refined", "--refine-positions")):
        t0 = time.perf_counter()
        if dirs[label].exists():
            raise SystemExit(f"{dirs[label]} exists: remove it or pick another --out")
        if lsc(["compile", a.model, "-o", str(dirs[label]), flag]) != 0:
            raise SystemExit(f"lsc compile {flag} failed")
        res["compile_seconds"][label] = round(time.perf_counter() - t0, 1)
    rep = json.loads((dirs["refined"] / "report.json").read_text())
    pr = rep["quantization"]["position_refinement"]
    res["refinement"] = {k: v for k, v in pr.items() if k != "changes"}
    for name, count in (("val", a.val), ("test", a.test)):
        res[name] = _score(dirs, name, count)
        print(name, json.dumps(res[name]), flush=True)
    (a.out / "refine.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res["refinement"]))


if __name__ == "__main__":
    main()
