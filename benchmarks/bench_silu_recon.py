"""SiLU-trained models through silu-to-hardswish: plain rewrite, mean-shift compensation
(the pass's default before the reconstruction) and block-wise reconstruction, measured
against the FP32 SiLU source on held-out images the pass never saw.

Per model: the semantics-preserving passes, then the pass three times (``silu_compensation``
off + ``silu_reconstruct`` off; compensation on + reconstruction off; compensation on +
reconstruction on), each with the same fitting source (``fidelity_samples`` fitting feeds
and as many held-out ones, which the pass uses to decide). The benchmark's own held-out
feeds are disjoint from both. Figures: per head branch cosine / rel-L2 and detection
agreement F1 (IoU >= 0.5, same class, conf 0.25, after NMS; ``lsc.passes.fidelity``), and
the pass's wall time on this machine.

Models:

- ``doclaynet``: the public ultralytics YOLOv8n DocLayNet detector (SiLU, trained; 1024²),
  fitting feeds = generated document pages (``lsc.data.documents``, indices 0..), held-out =
  the two real scans ``page.png`` / ``text.png`` (scikit-image) and 512² crops of them
  (resized to 1024² by the yolo letterbox), plus generated pages from index 100 on;
- ``lunar``: examples/models/yolov8n_seg_lunar_320.onnx (untrained SiLU + SE), fitting
  feeds = the built-in synthetic lunar scenes (seed 0), held-out = scenes of seed 1;
- ``--model PATH``: any SiLU YOLOv8 ONNX, with the lunar scenes.

Usage: ``python benchmarks/bench_silu_recon.py [doclaynet|lunar|PATH ...] [--fit N]
[--held N] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

VARIANTS = {"plain": {"silu_compensation": False, "silu_reconstruct": "off"},
            "mean-shift (before)": {"silu_compensation": True, "silu_reconstruct": "off"},
            "reconstruction": {"silu_compensation": True, "silu_reconstruct": "on"}}


class _Feeds:
    """A fidelity source over a fixed list of feeds."""

    def __init__(self, feeds):
        self._feeds = list(feeds)

    def feeds(self, limit=None):
        return iter(self._feeds[:limit])

    def describe(self):
        return f"{len(self._feeds)} fixed feeds"


def _prepared(path: Path):
    from lsc.compiler.importer import import_model
    from lsc.passes.base import PassContext, PassManager, build_pipeline
    from lsc.passes.pipeline import PRESERVING_PASSES

    model = import_model(path, {}).model
    return PassManager(build_pipeline(PRESERVING_PASSES)).run(model, PassContext())


def _image_feeds(images, model):
    """BGR uint8 images → yolo-letterboxed feeds of ``model``'s input."""
    from lsc.data.preprocess import preprocess

    vi = model.graph.input[0]
    shape = tuple(d.dim_value for d in vi.type.tensor_type.shape.dim)
    return [{vi.name: preprocess(img, shape, "yolo")} for img in images]


def _scan_views(size: int = 512):
    """The two real scans, whole and as four corner crops of ``size``² each (grey → BGR)."""
    import cv2
    from public_models import DOCUMENT_SCANS, public_photos

    views = []
    for name, p in public_photos(DOCUMENT_SCANS).items():
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        h, w = img.shape[:2]
        views.append(img)
        s = min(size, h, w)
        for y, x in ((0, 0), (0, w - s), (h - s, 0), (h - s, w - s)):
            views.append(img[y:y + s, x:x + s])
    return views


def _pages(start: int, count: int):
    from lsc.data.documents import render

    return [render("document", start + i, seed=0).image for i in range(count)]


def _doclaynet(fit: int, held: int):
    from public_models import public_model

    model = _prepared(public_model("yolov8n-doclaynet"))
    fit_feeds = _image_feeds(_pages(0, 2 * fit), model)
    held_feeds = _image_feeds(_scan_views() + _pages(100, held), model)
    return "yolov8n-doclaynet (public, trained SiLU, 1024²)", model, fit_feeds, held_feeds


def _lunar(path: Path, fit: int, held: int):
    from lsc.calib.sources import open_source

    model = _prepared(path)
    fit_src = open_source(None, model, pool=2 * fit, default_count=2 * fit, seed=0)
    held_src = open_source(None, model, pool=held, default_count=held, seed=1)
    fit_feeds = [dict(f) for f in fit_src.feeds(2 * fit)]
    held_feeds = [dict(f) for f in held_src.feeds(held)]
    return f"{path.name} (lunar scenes)", model, fit_feeds, held_feeds


def _outputs(model, feeds):
    from lsc.ir.ort import make_session

    sess = make_session(model)
    names = [o.name for o in sess.get_outputs()]
    return [dict(zip(names, sess.run(names, f))) for f in feeds]


def _lunar_test(count: int, hw: tuple[int, int]):
    """The first ``count`` images of the synthetic lunar test split (data seed 0, as
    ``lsc eval``) with their ground-truth masks and classes."""
    from lsc.data.lunar import generate_scene, scene_spec

    images, gts = [], []
    for i in range(count):
        seed, _, params = scene_spec(0, "test", i)
        sc = generate_scene(seed, hw, params)
        images.append(sc.image)
        gts.append((sc.masks, sc.classes))
    return images, gts


def mask_map(model, images, gts) -> float:
    """Mask mAP50-95 on the lunar test images (``lsc eval``'s conf 0.001, NMS IoU 0.7,
    100 detections, images / 255 in RGB order as the scenes are made)."""
    from lsc.compiler.evaluate import CONF_THRES, IOU_THRES, MAX_DET
    from lsc.ir.ort import make_session
    from lsc.tasks.yoloseg import YoloSegPostprocessor, evaluate_masks

    sess = make_session(model)
    name = sess.get_inputs()[0].name
    post, preds = None, []
    for img in images:
        x = np.ascontiguousarray((img.astype(np.float32) / 255.0).transpose(2, 0, 1)[None])
        o0, o1 = sess.run(["output0", "output1"], {name: x})
        post = post or YoloSegPostprocessor.for_outputs(o0.shape, o1.shape, img.shape[:2], max_det=MAX_DET,
                                                        conf_thres=CONF_THRES, iou_thres=IOU_THRES)
        preds.append(post(o0, o1).copy())
    return float(evaluate_masks(gts, preds).map50_95)


def _run(label, model, fit_feeds, held_feeds, fit: int, extra: dict, only: list[str],
         test: tuple | None = None) -> dict:
    from lsc.passes import fidelity as fd
    from lsc.passes import silu_to_hardswish as sh
    from lsc.passes.base import PassContext, PassManager

    hw = tuple(int(d) for d in next(iter(held_feeds[0].values())).shape[2:4])
    refs = _outputs(model, held_feeds)
    rows = {}
    source_map = None
    if test is not None:
        source_map = round(mask_map(model, *test), 4)
        print(f"  FP32 SiLU source mask mAP50-95 {source_map} on {len(test[0])} lunar test images")
    for name, opts in VARIANTS.items():
        if only and name not in only:
            continue
        opts = {**opts, **extra} if opts["silu_reconstruct"] == "on" else opts
        ctx = PassContext(fidelity_source=_Feeds(fit_feeds), fidelity_samples=fit, options=dict(opts))
        pm = PassManager([sh.SiluToHardSwish()])
        t0 = time.perf_counter()
        out = pm.run(model, ctx)
        seconds = time.perf_counter() - t0
        stats = pm.records[0].stats
        cmp = fd.compare(refs, _outputs(out, held_feeds), hw)
        rec = stats.get("reconstruction", {})
        rows[name] = {"seconds": round(seconds, 1), "branches": cmp["branches"], "task": cmp["task"],
                      "pass_summary": stats.get("fidelity_line"), "kept": stats.get("kept_model"),
                      "recon_seconds": rec.get("seconds"), "convs_changed": len(rec.get("convs_changed", [])),
                      "units": len(rec.get("units", [])), "recon_decision": rec.get("decision"),
                      "mask_map50_95": None if test is None else round(mask_map(out, *test), 4)}
        _print_row(name, rows[name])
    return {"model": label, "fit_feeds": fit, "pass_holdout_feeds": fit, "source_mask_map50_95": source_map,
            "benchmark_heldout_feeds": len(held_feeds), "variants": rows}


def _print_row(name, r):
    br = " ".join(f"{k.split('[')[-1].rstrip(']')} {v['cosine']:.4f}/{v['rel_l2']:.3f}"
                  for k, v in r["branches"].items())
    t = r["task"]
    f1 = t.get("agreement_f1") if isinstance(t, dict) else None
    dets = f"{t['detections_original']}→{t['detections_replaced']}" if isinstance(t, dict) else "-"
    print(f"  {name:<22} {br}  F1 {f1 if f1 is None else round(f1, 3)} (dets {dets})  "
          f"pass {r['seconds']} s, recon {r['recon_seconds']} s, convs changed {r['convs_changed']}"
          f"/{r['units']} ({r['recon_decision']})"
          + (f"  mask mAP50-95 {r['mask_map50_95']}" if r.get("mask_map50_95") is not None else ""), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="*", default=["lunar", "doclaynet"])
    ap.add_argument("--only", action="append", default=[], choices=list(VARIANTS),
                    help="run only these variants (repeatable; default all)")
    ap.add_argument("--fit", type=int, default=8, help="fitting feeds (as many held out by the pass)")
    ap.add_argument("--held", type=int, default=16, help="benchmark held-out feeds (generated part)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--map", type=int, default=0, metavar="N",
                    help="also mask mAP50-95 on N lunar test images (lunar models)")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="extra pass option for the reconstruction variant (repeatable)")
    args = ap.parse_args(argv)
    results = []
    for m in args.models:
        if m == "doclaynet":
            label, model, ff, hf = _doclaynet(args.fit, args.held)
        else:
            path = ROOT / "examples/models/yolov8n_seg_lunar_320.onnx" if m == "lunar" else Path(m)
            label, model, ff, hf = _lunar(path, args.fit, args.held)
        print(f"{label}: {args.fit}+{args.fit} pass feeds, {len(hf)} benchmark held-out feeds", flush=True)
        extra = dict(kv.split("=", 1) for kv in args.option)
        test = None
        if args.map and m != "doclaynet":
            shape = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
            test = _lunar_test(args.map, (shape[2], shape[3]))
        results.append(_run(label, model, ff, hf, args.fit, extra, args.only, test))
    if args.json:
        with tempfile.NamedTemporaryFile("w", dir=args.json.parent, delete=False, suffix=".tmp") as f:
            json.dump(results, f, indent=1)
        Path(f.name).replace(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
