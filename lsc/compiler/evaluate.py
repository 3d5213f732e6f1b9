"""``lsc eval``: the accuracy table of INT8 calibration methods on the synthetic lunar test split.

For one model, every calibration configuration is compiled with the real driver
(``lsc.compiler.driver.compile_model``, the built-in synthetic calibration source, i.e. what
``lsc compile`` does without ``--calib``) and the test split is run through

- ``fp32_source``: the imported source model in ONNX Runtime (opsets upgraded, shapes pinned);
- ``fp32``: ``optimized.onnx`` (the legalized float graph that gets quantized) in ORT, from
  the first configuration compiled -- the reference for drop and recovery;
- per INT8 configuration, ``ort`` = ``quantized.onnx`` in ORT and ``dpu`` = ``model.xmodel``
  in the bit-exact DPU simulator.

FP32 rows run on ORT only; their ``dpu`` columns repeat the ORT numbers (the float
reference of both INT8 backends), and the JSON marks them ``"runs_on": "ort-fp32"``.

Rows (``METHODS``): ``rc`` random calibration without bias correction, over ``seeds``
(mean ± sample std, ddof=1); ``rc_bc`` the same with bias correction; ``avis`` and
``avis_bc`` AVIS selection (seed ``seeds[0]``) without / with bias correction; ``default``
what ``lsc compile MODEL`` does (DEFAULT_CALIB_METHOD, bias correction on, the driver's
DEFAULT_CALIB_POOL / DEFAULT_CALIB_SIZE unless ``default_pool`` / ``default_size`` are
given). Configurations that resolve to the same (method, pool, size, seed, bias correction)
are compiled once and shared (the JSON lists each row's configurations).

Per backend b and row r (means over the row's seeds), with m = mask mAP50-95::

    drop_pct(r)  = 100 * (m_fp32 - m_r) / m_fp32
    recovery(r)  = (m_r - m_rc) / (m_fp32 - m_rc)         (m_rc = mean over the RC seeds)

``None`` where the denominator is 0 (|.| < 1e-12), e.g. an untrained model.

Test split: image i is ``generate_scene(*scene_spec(data_seed, 'test', i))`` at the model's
input size, exactly the ``test`` split of ``lsc data lunar --seed data_seed``; feeds are RGB
/ 255 as float32 (1, 3, H, W). Post-processing: ``YoloSegPostprocessor`` with conf 0.001,
IoU 0.7, max_det 100 (the mAP setting), native (input-resolution) masks; metrics
``evaluate_masks`` (COCO mask mAP50-95, mAP50, mean matched IoU, plus ``per_class_ap`` and
``by_area`` for the ``AREA_RANGES`` size buckets, COCO's area-range rules). Masks are kept
bit-packed between inference and scoring (1 bit per pixel), so memory is about count * (max_det + objects) * H * W / 8 bytes per configuration.

Outputs in ``out_dir``: ``eval.json``, ``eval.md`` (``format_table``) and
``predictions_lowlight.png``: the darkest test frame (lowest mean pixel value) of a
low-light regime (dark / low sun; any regime if the split has none) with its
masks of score >= 0.25 from FP32, INT8 RC (first seed) and INT8 AVIS+BC (first backend listed).
"""

from __future__ import annotations

import hashlib
import json
import math
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from collections.abc import Sequence
from typing import Callable

import numpy as np
import onnx

from lsc.errors import LscInputError
from lsc.ir.progress import OFF, Progress

METHODS = ("rc", "rc_bc", "avis", "avis_bc", "default")
BACKENDS = ("ort", "dpu")     # the default --backends: the INT8 backends of a default compile


def _backend_roles(compile_backend: str):
    """(the float backend that runs the FP32 rows, the INT8 backends of a compile for
    ``compile_backend``) from its reference chain in the registry."""
    from lsc.backends import registry
    from lsc.backends.base import Stage

    chain = registry.reference_chain(compile_backend)
    floats = [b for b in chain if b.stage == Stage.FLOAT]
    if not floats:
        raise LscInputError(f"backend {compile_backend!r} has no float reference to score FP32 rows")
    return floats[-1], [b for b in chain if b.stage == Stage.QUANTIZED]
LABELS = {
    "fp32_source": "FP32 source model (ORT)",
    "fp32": "FP32 legalized (optimized.onnx, ORT)",
    "rc": "INT8 random calibration (RC)",
    "rc_bc": "INT8 RC + bias correction",
    "avis": "INT8 AVIS",
    "avis_bc": "INT8 AVIS + bias correction",
    "default": "INT8 lsc default",
}
CONF_THRES = 0.001
IOU_THRES = 0.7
MAX_DET = 100
VIS_CONF = 0.25
# Instance-size buckets of the by-area figures: closed ranges of mask pixel counts (COCO's
# area-range test), so (0, 63) is area < 64; 1e10 is COCO's "no upper bound" (1e5**2).
AREA_RANGES = {"area<64": (0, 63), "64<=area<256": (64, 255), "area>=256": (256, 1e10)}
# Bootstrap intervals over test images (``bootstrap_resamples`` / ``lsc eval --bootstrap``)
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0
CI_LEVEL = 0.95


def bootstrap_weights(n_images: int, resamples: int, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """(resamples, n_images) int: how often each test image occurs in each resample (n draws
    with replacement, ``numpy.random.default_rng(seed)``). The same matrix serves every
    configuration and backend, so the resamples are paired across rows."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, n_images, size=(resamples, n_images))
    return np.stack([np.bincount(d, minlength=n_images) for d in draws]) if resamples else \
        np.zeros((0, n_images), np.int64)


def _mask_rows(obj, n: int) -> np.ndarray:
    """(n, bytes) uint8: each mask's pixels bit-packed in one row. A ``_Packed`` whose masks
    fill whole bytes is used as stored (no unpacking); anything else (a ``_Packed`` or a
    (n, H, W) array) is packed row by row."""
    if n == 0:
        return np.zeros((0, 1), np.uint8)
    if isinstance(obj, _Packed):
        shape = obj._shape
        if len(shape) == 3 and (shape[1] * shape[2]) % 8 == 0:
            return obj._bits.reshape(n, -1)
        obj = obj.masks
    m = np.asarray(obj, dtype=bool).reshape(n, -1)
    return np.packbits(m, axis=1)


def _iou_bits(P: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``metrics.mask_iou`` on bit-packed rows: exact integer intersections and unions, so
    the float64 IoUs are bit-identical to it."""
    n, K = P.shape[0], G.shape[0]
    out = np.zeros((n, K), dtype=np.float64)
    if n == 0 or K == 0:
        return out
    ap = np.bitwise_count(P).sum(axis=1, dtype=np.int64)
    ag = np.bitwise_count(G).sum(axis=1, dtype=np.int64)
    inter = np.empty((n, K), dtype=np.int64)
    for k in range(K):
        inter[:, k] = np.bitwise_count(P & G[k]).sum(axis=1, dtype=np.int64)
    union = (ap[:, None] + ag[None, :] - inter).astype(np.float64)
    np.divide(inter.astype(np.float64), union, out=out, where=union > 0)
    return out


class MatchLists:
    """Per class, every prediction of the test split in ``evaluate_masks``'s accumulation
    order (images in order, each image's predictions score-sorted and capped at max_det,
    then a stable sort by score): its image, its match flags at the ten IoU thresholds; and
    the ground-truth count per image. ``map(w)`` is the COCO mAP of the dataset in which
    image i occurs w[i] times, recomputed exactly from these lists (w = 1: the same numbers
    as ``evaluate_masks``, area range "all")."""

    def __init__(self, gts, preds, max_dets: int = MAX_DET):
        from lsc.tasks.yoloseg.metrics import match_image_class

        per: dict[int, dict[str, list]] = {}
        n = len(gts)
        for i in range(n):
            gp = gts.items[i] if isinstance(gts, _PackedGts) else None
            gc = np.asarray(gp.classes if gp is not None else gts[i][1],
                            dtype=np.int64).reshape(-1)
            gbits = _mask_rows(gp if gp is not None else gts[i][0], gc.shape[0])
            p = preds[i]
            pc = np.asarray(p.classes, dtype=np.int64).reshape(-1)
            ps = np.asarray(p.scores, dtype=np.float64).reshape(-1)
            pbits = _mask_rows(p, pc.shape[0])
            for c in np.union1d(gc, pc).tolist():
                g = np.flatnonzero(gc == c)
                d = np.flatnonzero(pc == c)
                d = d[np.argsort(-ps[d], kind="mergesort")][:max_dets]
                matched, _ = match_image_class(_iou_bits(pbits[d], gbits[g]))
                e = per.setdefault(int(c), {"scores": [], "matched": [], "img": [],
                                            "ngt": np.zeros(n, np.int64)})
                e["scores"].append(ps[d])
                e["matched"].append(matched)
                e["img"].append(np.full(d.shape[0], i, np.int64))
                e["ngt"][i] += g.shape[0]
        self.classes = {}
        for c in sorted(per):
            e = per[c]
            scores = np.concatenate(e["scores"])
            order = np.argsort(-scores, kind="mergesort")
            self.classes[c] = (np.concatenate(e["img"])[order],
                               np.concatenate(e["matched"], axis=1)[:, order], e["ngt"])

    def map(self, w: np.ndarray) -> tuple[float, float]:
        """(mAP50-95, mAP50) with image i counted w[i] times (module docstring of
        lsc.tasks.yoloseg.metrics for the rules; -1 when no class has ground truth)."""
        from lsc.tasks.yoloseg.metrics import precision_at_recall

        aps = []
        for img, matched, ngt_img in self.classes.values():
            ngt = int(np.dot(w, ngt_img))
            if ngt == 0:
                continue
            idx = np.repeat(np.arange(img.shape[0]), w[img])
            dtm = matched[:, idx]
            q = precision_at_recall(dtm, ~dtm, ngt)
            aps.append(q)
        if not aps:
            return -1.0, -1.0
        st = np.stack(aps, axis=2)          # (T, R, classes), reduced as evaluate_masks does
        return float(np.mean(st)), float(np.mean(st[0]))

    def bootstrap(self, weights: np.ndarray) -> dict[str, np.ndarray]:
        """{"map50_95": (B,), "map50": (B,)} over the resamples ``weights`` (B, n)."""
        vals = np.array([self.map(w) for w in weights], dtype=np.float64).reshape(-1, 2)
        return {"map50_95": vals[:, 0], "map50": vals[:, 1]}


@dataclass(frozen=True)
class CalibConfig:
    """One compile: calibration method, pool N, set size K, seed, bias correction, weight
    reconstruction (only the ``default`` row: the paper's RC / AVIS rows round to nearest)."""

    method: str
    pool: int
    size: int
    seed: int
    bias_correction: bool
    reconstruct: bool = False

    @property
    def key(self) -> str:
        return (f"{self.method}-N{self.pool}-K{self.size}-s{self.seed}"
                f"-{'bc' if self.bias_correction else 'nobc'}"
                + ("-recon" if self.reconstruct else ""))


class _Packed:
    """Bit-packed (n, H, W) bool masks; ``.masks`` unpacks on access (for evaluate_masks)."""

    __slots__ = ("boxes", "scores", "classes", "_bits", "_shape")

    def __init__(self, boxes, scores, classes, masks):
        self.boxes = np.array(boxes, dtype=np.float32)
        self.scores = np.array(scores, dtype=np.float32)
        self.classes = np.array(classes, dtype=np.int64)
        self._shape = tuple(np.shape(masks))
        self._bits = np.packbits(np.asarray(masks, dtype=bool).reshape(-1))

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @property
    def masks(self) -> np.ndarray:
        n = int(np.prod(self._shape))
        return np.unpackbits(self._bits, count=n).astype(bool).reshape(self._shape)


class _PackedGts(Sequence):
    """Ground truth as a sequence of (masks, classes), masks unpacked per access."""

    def __init__(self, items: list[_Packed]):
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i):
        p = self.items[i]
        return p.masks, p.classes


def parse_int_list(text: str, what: str) -> tuple[int, ...]:
    """'0,1,2' -> (0, 1, 2); non-negative integers, at least one."""
    try:
        vals = tuple(int(t) for t in str(text).split(",") if t.strip())
    except ValueError:
        raise LscInputError(f"{what}: expected comma-separated integers, got {text!r}") from None
    if not vals or any(v < 0 for v in vals):
        raise LscInputError(f"{what}: expected non-negative integers, got {text!r}")
    return vals


def parse_names(text: str, allowed: Sequence[str], what: str) -> tuple[str, ...]:
    """'ort,dpu' -> ('ort', 'dpu'), each one of ``allowed``."""
    vals = tuple(t.strip() for t in str(text).split(",") if t.strip())
    bad = [v for v in vals if v not in allowed]
    if not vals or bad:
        raise LscInputError(f"{what}: choose from {', '.join(allowed)}; got {text!r}")
    return tuple(dict.fromkeys(vals))


def lunar_test_split(count: int, size: tuple[int, int], data_seed: int = 0,
                     progress: Progress = OFF):
    """(images uint8 list, packed ground truth, scene seeds, regimes) of the test split."""
    return lunar_split("test", count, size, data_seed, progress)


def lunar_split(split: str, count: int, size: tuple[int, int], data_seed: int = 0,
                progress: Progress = OFF):
    """(images uint8 list, packed ground truth, scene seeds, regimes) of the first ``count``
    frames of the lunar ``split`` (``test``, ``val``, ...) of ``data_seed``."""
    from lsc.data.lunar import generate_scene, scene_spec

    images, gts, seeds, regimes = [], [], [], []
    for i in progress(range(count), total=count, desc=f"eval: {split} split"):
        s, reg, params = scene_spec(data_seed, split, i)
        sc = generate_scene(s, size, params)
        images.append(sc.image)
        gts.append(_Packed(sc.boxes, np.ones(len(sc.classes)), sc.classes, sc.masks))
        seeds.append(s)
        regimes.append(reg)
    return images, gts, seeds, regimes


LOWLIGHT_REGIMES = ("dark", "low_sun")


def lowlight_index(images: Sequence[np.ndarray], regimes: Sequence[str]) -> int:
    """The darkest (lowest mean pixel) frame of a low-light regime, else of all frames."""
    cand = [i for i, r in enumerate(regimes) if r in LOWLIGHT_REGIMES] or list(range(len(images)))
    return min(cand, key=lambda i: (float(images[i].mean()), i))


def _feed(name: str, image: np.ndarray) -> dict[str, np.ndarray]:
    x = image.astype(np.float32) * np.float32(1.0 / 255.0)
    return {name: np.ascontiguousarray(x.transpose(2, 0, 1)[None])}


class _Scorer:
    """Runs a callable feed -> outputs over the test images, post-processes, scores."""

    def __init__(self, input_name: str, output_names: tuple[str, str], images, gts, keep: int,
                 weights: np.ndarray | None = None, progress: Progress = OFF):
        self.input_name = input_name
        self.progress = progress
        self.out0, self.out1 = output_names
        self.images = images
        self.gts = _PackedGts(gts)
        self.keep = keep
        self.post = None
        self.weights = weights            # bootstrap resamples (B, n) or None
        self.last_boot: dict | None = None   # the last score() call's resampled mAPs
        self.boot_cache: dict[str, dict] = {}
        self.boot_seconds = 0.0

    def _postprocessor(self, o0: np.ndarray, o1: np.ndarray):
        from lsc.tasks.yoloseg import YoloSegPostprocessor

        if self.post is None:
            self.post = YoloSegPostprocessor.for_outputs(
                o0.shape, o1.shape, self.images[0].shape[:2], max_det=MAX_DET,
                conf_thres=CONF_THRES, iou_thres=IOU_THRES)
        return self.post

    def score(self, run: Callable[[dict], dict], desc: str = "eval: run") -> tuple[dict, object]:
        """(metrics dict, detections of image ``keep``)."""
        from lsc.data.lunar import CLASS_NAMES
        from lsc.tasks.yoloseg import evaluate_masks

        preds, kept = [], None
        self.last_boot = None
        for i, img in enumerate(self.progress(self.images, total=len(self.images), desc=desc)):
            out = run(_feed(self.input_name, img))
            o0, o1 = np.asarray(out[self.out0]), np.asarray(out[self.out1])
            det = self._postprocessor(o0, o1)(o0, o1)
            preds.append(_Packed(det.boxes, det.scores, det.classes, det.masks))
            if i == self.keep:
                kept = det.copy()
        m = evaluate_masks(self.gts, preds, area_ranges=AREA_RANGES)
        if self.weights is not None and len(self.weights):
            t0 = time.perf_counter()
            h = hashlib.sha256()
            for p in preds:
                h.update(p._bits.tobytes() + p.scores.tobytes() + p.classes.tobytes()
                         + str(p._shape).encode())
            key = h.hexdigest()
            if key not in self.boot_cache:        # e.g. the DPU repeating ORT's detections
                self.boot_cache[key] = MatchLists(self.gts, preds).bootstrap(self.weights)
            self.last_boot = self.boot_cache[key]
            self.boot_seconds += time.perf_counter() - t0
        # {class: AP} -> {name: AP} over every class of the head, -1.0 where it has no
        # ground truth; 0 rock, 1 crater for a 2-class head, else the index as a string
        nc = self.post.num_classes if self.post is not None else 0

        def names(ap: dict) -> dict:
            return {(CLASS_NAMES[c] if nc == len(CLASS_NAMES) and c < nc else str(c)): float(ap.get(c, -1.0))
                    for c in sorted(set(range(nc)) | set(ap))}

        return {"map50_95": m.map50_95, "map50": m.map50, "mean_iou": m.mean_iou,
                "num_pred": m.num_pred, "num_matched": m.num_matched, "num_gt": m.num_gt,
                "per_class_ap": names(m.per_class_ap),
                "by_area": {r: {"area_range": list(e["area_range"]), "map50_95": e["map50_95"],
                                "map50": e["map50"], "per_class_ap": names(e["per_class_ap"]),
                                "num_gt": e["num_gt"]}
                            for r, e in m.by_area.items()}}, kept


def plan(methods: Sequence[str], seeds: Sequence[int], pool: int, size: int,
         default_pool: int, default_size: int) -> dict[str, list[CalibConfig]]:
    """Row name -> the configurations it averages over."""
    from lsc.compiler.config import DEFAULT_RECONSTRUCT
    from lsc.compiler.driver import DEFAULT_CALIB_METHOD

    rows = {}
    for name in methods:
        if name == "rc":
            rows[name] = [CalibConfig("random", pool, size, s, False) for s in seeds]
        elif name == "rc_bc":
            rows[name] = [CalibConfig("random", pool, size, s, True) for s in seeds]
        elif name == "avis":
            rows[name] = [CalibConfig("avis", pool, size, seeds[0], False)]
        elif name == "avis_bc":
            rows[name] = [CalibConfig("avis", pool, size, seeds[0], True)]
        elif name == "default":
            rows[name] = [CalibConfig(DEFAULT_CALIB_METHOD, default_pool, default_size, 0, True,
                                      DEFAULT_RECONSTRUCT)]
        else:
            raise LscInputError(f"unknown method row {name!r}; choose from {', '.join(METHODS)}")
    return rows


def _summarize(per_config: list[dict]) -> dict:
    """Mean (and sample std over seeds) of each metric."""
    out: dict = {"n": len(per_config)}
    for k in ("map50_95", "map50", "mean_iou"):
        v = np.array([m[k] for m in per_config], dtype=np.float64)
        out[k] = float(v.mean())
        out[k + "_std"] = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return out


def _ratio(num: float, den: float):
    return None if abs(den) < 1e-12 else float(num / den)


def _add_drop_recovery(rows: list[dict], backends: Sequence[str]) -> None:
    by = {r["name"]: r for r in rows}
    for b in backends:
        ref = by["fp32"]["backends"][b]["map50_95"]
        rc = by["rc"]["backends"][b]["map50_95"] if "rc" in by else None
        for r in rows:
            e = r["backends"][b]
            e["drop_pct"] = _ratio(100.0 * (ref - e["map50_95"]), ref)
            e["recovery"] = None if rc is None else _ratio(e["map50_95"] - rc, ref - rc)


def _interval(v: np.ndarray):
    """[lo, hi] percentile interval at CI_LEVEL of the finite resampled values, or None."""
    v = np.asarray(v, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    a = 100.0 * (1.0 - CI_LEVEL) / 2.0
    lo, hi = np.percentile(v, [a, 100.0 - a])
    return [float(lo), float(hi)]


def _add_intervals(rows: list[dict], backends: Sequence[str], boots: dict[str, dict]) -> None:
    """Bootstrap intervals of every row's mAP50-95, mAP50, drop and recovery (per resample:
    the row's mean over its configurations, then the same formulas as the point figures on
    the same resample), and ``overlaps``: the rows whose mAP50-95 intervals overlap this
    one's."""
    by = {r["name"]: r for r in rows}
    for b in backends:
        res: dict[str, dict[str, np.ndarray]] = {}
        for r in rows:
            if r["runs_on"] == "ort-fp32":
                bt = boots[r["name"]]
                res[r["name"]] = {k: bt[k] for k in ("map50_95", "map50")}
            else:
                res[r["name"]] = {k: np.mean([boots[f"{c['key']}:{b}"][k] for c in r["configs"]],
                                             axis=0) for k in ("map50_95", "map50")}
        ref = res["fp32"]["map50_95"]
        rc = res["rc"]["map50_95"] if "rc" in by else None
        with np.errstate(divide="ignore", invalid="ignore"):
            for r in rows:
                e, m = r["backends"][b], res[r["name"]]["map50_95"]
                e["map50_95_ci"] = _interval(m)
                e["map50_ci"] = _interval(res[r["name"]]["map50"])
                drop = np.where(np.abs(ref) < 1e-12, np.nan, 100.0 * (ref - m) / ref)
                e["drop_pct_ci"] = None if e["drop_pct"] is None else _interval(drop)
                if rc is None or e["recovery"] is None:
                    e["recovery_ci"] = None
                else:
                    den = ref - rc
                    e["recovery_ci"] = _interval(np.where(np.abs(den) < 1e-12, np.nan,
                                                          (m - rc) / den))
        for r in rows:
            ci = r["backends"][b]["map50_95_ci"]
            r["backends"][b]["overlaps"] = [
                o["name"] for o in rows if o is not r and ci and o["backends"][b]["map50_95_ci"]
                and ci[0] <= o["backends"][b]["map50_95_ci"][1]
                and o["backends"][b]["map50_95_ci"][0] <= ci[1]]


def evaluate(model_path: str | Path, out_dir: str | Path, test_count: int = 100,
             calib_pool: int | None = None, calib_size: int | None = None,
             random_seeds: Sequence[int] = (0, 1, 2, 3, 4), methods: Sequence[str] = METHODS,
             backends: Sequence[str] = BACKENDS, data_seed: int = 0,
             default_pool: int | None = None, default_size: int | None = None,
             bootstrap_resamples: int = BOOTSTRAP_RESAMPLES, bootstrap_seed: int = BOOTSTRAP_SEED,
             log: Callable[[str], None] = print, progress: Progress = OFF) -> dict:
    """Compile every configuration, run the test split, write eval.json / eval.md / png.
    ``progress`` draws a bar over each pass over the test images (lsc.ir.progress).

    ``calib_pool`` / ``calib_size`` (N, K of the RC and AVIS rows) and ``default_pool`` /
    ``default_size`` default to the driver's DEFAULT_CALIB_POOL / DEFAULT_CALIB_SIZE.
    Returns the eval.json content.
    """
    from lsc.compiler.config import CompileOptions
    from lsc.compiler.driver import DEFAULT_CALIB_POOL, DEFAULT_CALIB_SIZE, compile_model
    from lsc.compiler.importer import import_model
    from lsc.ir.graph import real_inputs

    _require_matplotlib()
    t_start = time.perf_counter()
    if isinstance(test_count, bool) or not isinstance(test_count, int) or test_count < 1:
        raise LscInputError(f"--test-count must be a positive integer, got {test_count!r}")
    seeds = tuple(int(s) for s in random_seeds)
    if not seeds or any(s < 0 for s in seeds):
        raise LscInputError(f"--seeds must be non-negative integers, got {random_seeds!r}")
    methods = parse_names(",".join(methods), METHODS, "--methods")
    float_backend, int8_backends = _backend_roles(CompileOptions.backend)
    backends = parse_names(",".join(backends), tuple(b.name for b in int8_backends), "--backends")
    pool = calib_pool or DEFAULT_CALIB_POOL
    size = calib_size or min(DEFAULT_CALIB_SIZE, pool)
    dpool = default_pool or DEFAULT_CALIB_POOL
    dsize = default_size or min(DEFAULT_CALIB_SIZE, dpool)
    for flag, n, k in (("--calib", pool, size), ("default", dpool, dsize)):
        if n < 1 or k < 1 or k > n:
            raise LscInputError(f"{flag} size {k} must be in [1, pool {n}]")
    rows_plan = plan(methods, seeds, pool, size, dpool, dsize)
    from lsc.compiler.outdir import check_writable_dir

    check_writable_dir(out_dir, "output directory (-o)")   # before any work starts

    model_path = Path(model_path)
    imported = import_model(model_path)
    ins = real_inputs(imported.model)
    if len(ins) != 1 or len(ins[0][1]) != 4 or ins[0][1][:2] != (1, 3) or None in ins[0][1]:
        raise LscInputError(f"lsc eval needs a single static 1x3xHxW input, got {ins}")
    input_name, (_, _, H, W) = ins[0][0], ins[0][1]
    outs = [o.name for o in imported.model.graph.output]
    if len(outs) < 2:
        raise LscInputError(f"lsc eval needs YOLOv8-seg outputs (output0, output1), got {outs}")
    out_names = ("output0", "output1") if {"output0", "output1"} <= set(outs) else tuple(outs[:2])

    log(f"eval: test split, {test_count} images {H}x{W} (data seed {data_seed})")
    images, gts, scene_seeds, regimes = lunar_test_split(test_count, (H, W), data_seed,
                                                         progress)
    dark = lowlight_index(images, regimes)
    if isinstance(bootstrap_resamples, bool) or not isinstance(bootstrap_resamples, int) \
            or bootstrap_resamples < 0:
        raise LscInputError(f"--bootstrap must be a non-negative integer, got {bootstrap_resamples!r}")
    weights = (bootstrap_weights(test_count, bootstrap_resamples, bootstrap_seed)
               if bootstrap_resamples else None)
    scorer = _Scorer(input_name, out_names, images, gts, keep=dark, weights=weights,
                     progress=progress)
    boots: dict[str, dict] = {}       # "fp32_source" / "fp32" / "<config key>:<backend>"
    seconds: dict[str, float] = {}
    kept: dict[str, object] = {}

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    def timed(label, fn):
        t0 = time.perf_counter()
        r = fn()
        seconds[label] = round(time.perf_counter() - t0, 3)
        return r


    unique: dict[str, CalibConfig] = {}
    for cfgs in rows_plan.values():
        for c in cfgs:
            unique.setdefault(c.key, c)
    results: dict[str, dict[str, dict]] = {}
    fp32 = None
    opt_sha: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix=".eval-", dir=out_dir) as work:
        src_path = Path(work) / "source.onnx"
        onnx.save(imported.model, str(src_path))
        src_run = float_backend.load(src_path)
        fp32_src, kept["fp32_source"] = timed("run:fp32_source", lambda: scorer.score(src_run.run, "eval: fp32 source"))
        boots["fp32_source"] = scorer.last_boot
        for j, (key, c) in enumerate(unique.items()):
            log(f"eval: [{j + 1}/{len(unique)}] compile {key}")
            res = timed(f"compile:{key}", lambda: compile_model(CompileOptions(
                model=model_path, out_dir=Path(work) / key, calib_method=c.method,
                calib_pool=c.pool, calib_size=c.size, seed=c.seed,
                bias_correction=c.bias_correction, reconstruct=c.reconstruct),
                log=lambda _m: None, progress=progress))
            if fp32 is None:
                opt = float_backend.load(res.out_dir / float_backend.artifact)
                fp32, kept["fp32"] = timed("run:fp32", lambda: scorer.score(opt.run, "eval: fp32"))
                boots["fp32"] = scorer.last_boot
                fp32_from = key
            results[key] = {}
            opt_sha[key] = hashlib.sha256(
                (res.out_dir / float_backend.artifact).read_bytes()).hexdigest()
            for b in (x for x in int8_backends if x.name in backends):
                runner = b.load(res.out_dir / b.artifact)
                results[key][b.name], kept[f"{key}:{b.name}"] = timed(
                    f"run:{b.name}:{key}", lambda: scorer.score(runner.run, f"eval: {b.name} {key}"))
                boots[f"{key}:{b.name}"] = scorer.last_boot
            log("eval:   " + ", ".join(f"{b} mAP50-95 {results[key][b]['map50_95']:.4f}"
                                      for b in backends))

    rows = [{"name": n, "label": LABELS[n], "runs_on": "ort-fp32", "configs": [],
             "backends": {b: {**_summarize([m]), "per_config": [m]} for b in backends}}
            for n, m in (("fp32_source", fp32_src), ("fp32", fp32))]
    for name, cfgs in rows_plan.items():
        rows.append({"name": name, "label": LABELS[name], "runs_on": "int8",
                     "configs": [asdict(c) | {"key": c.key} for c in cfgs],
                     "backends": {b: {**_summarize([results[c.key][b] for c in cfgs]),
                                      "per_config": [results[c.key][b] for c in cfgs]}
                                  for b in backends}})
    _add_drop_recovery(rows, backends)
    if weights is not None:
        _add_intervals(rows, backends, boots)
    for r in rows:
        keys = [c["key"] for c in r["configs"]]
        r["same_configs_as"] = [o["name"] for o in rows
                                if o is not r and keys and [c["key"] for c in o["configs"]] == keys]

    result = {
        "schema_version": 1,
        "model": str(model_path), "model_sha256": imported.sha256, "input_hw": [H, W],
        "test": {"split": "test", "data_seed": data_seed, "count": test_count,
                 "scene_seeds": scene_seeds, "regimes": regimes, "lowlight_index": dark},
        "calibration": {"source": "lsc.data.lunar synthetic (lsc compile without --calib)",
                        "pool": pool, "size": size, "seeds": list(seeds),
                        "default": {"pool": dpool, "size": dsize}},
        "postprocess": {"conf_thres": CONF_THRES, "iou_thres": IOU_THRES, "max_det": MAX_DET},
        "backends": list(backends), "fp32_from": fp32_from,
        "optimized_sha256": opt_sha, "optimized_variants": len(set(opt_sha.values())),
        "rows": rows,
        "recovery": "(mAP_method - mAP_RC) / (mAP_FP32 - mAP_RC), mask mAP50-95, "
                    "FP32 = the legalized optimized.onnx",
        "bootstrap": ({"resamples": bootstrap_resamples, "seed": bootstrap_seed,
                       "level": CI_LEVEL, "unit": "test image",
                       "interval": "percentile, paired across rows",
                       "seconds": round(scorer.boot_seconds, 3)}
                      if weights is not None else None),
    }
    figure = out_dir / "predictions_lowlight.png"
    panels = [("input", None), (LABELS["fp32"], kept["fp32"])]
    b0 = backends[0]
    if "rc" in rows_plan:
        panels.append((f"{LABELS['rc']} seed {seeds[0]} ({b0})", kept[f"{rows_plan['rc'][0].key}:{b0}"]))
    if "avis_bc" in rows_plan:
        panels.append((f"{LABELS['avis_bc']} ({b0})", kept[f"{rows_plan['avis_bc'][0].key}:{b0}"]))
    result["figure"] = str(figure)
    seconds["total"] = round(time.perf_counter() - t_start, 3)
    result["seconds"] = seconds
    # the figures are written before anything is drawn: a failing plot loses no measurement
    (out_dir / "eval.json").write_text(json.dumps(result, indent=1, sort_keys=False) + "\n")
    (out_dir / "eval.md").write_text(format_table(result))
    plot_predictions(images[dark], panels, figure,
                     f"test image {dark} (regime {regimes[dark]}, mean pixel "
                     f"{images[dark].mean():.1f}), masks with score >= {VIS_CONF}")
    log(f"eval: wrote {out_dir}/ (eval.json, eval.md, predictions_lowlight.png)")
    return result


def _fmt(v, std=None, pct=False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    digits = 1 if pct else 3
    v = round(float(v), digits) + 0.0  # a tiny negative rounds to -0.0; print it as 0.0
    s = f"{v:.{digits}f}%" if pct else f"{v:.{digits}f}"
    if std:
        s += f" ± {std:.3f}"
    return s


def format_table(result: dict) -> str:
    """The markdown table: one line per row, per backend mAP50-95 / mAP50 / IoU / drop / recovery;
    beneath it the FP32 row's mAP50-95 by class and instance size (``_size_table``)."""
    cal, test = result["calibration"], result["test"]
    bs = result["backends"]
    lines = [f"# lsc eval: {result['model']}", "",
             f"Test split: {test['count']} synthetic lunar images {result['input_hw'][0]}x"
             f"{result['input_hw'][1]} (data seed {test['data_seed']}). Calibration: built-in "
             f"synthetic pool N={cal['pool']}, K={cal['size']}, RC seeds "
             f"{','.join(map(str, cal['seeds']))}; lsc default N={cal['default']['pool']}, "
             f"K={cal['default']['size']}. Mask metrics, conf {result['postprocess']['conf_thres']}, "
             f"IoU {result['postprocess']['iou_thres']}, max_det {result['postprocess']['max_det']}. "
             f"FP32 rows run on ORT (their dpu columns repeat ORT). Recovery = "
             f"(mAP − mAP_RC) / (mAP_FP32 − mAP_RC) on mAP50-95; ± = sample std over seeds.", ""]
    head = "| method | n |"
    sep = "|---|---|"
    for b in bs:
        head += f" {b} mAP50-95 | {b} mAP50 | {b} IoU | {b} drop | {b} recovery |"
        sep += "---|---|---|---|---|"
    lines += [head, sep]
    for r in result["rows"]:
        line = f"| {r['label']} | {r['backends'][bs[0]]['n']} |"
        for b in bs:
            e = r["backends"][b]
            line += (f" {_fmt(e['map50_95'], e['map50_95_std'])}{_ci(e, 'map50_95')}"
                     f" | {_fmt(e['map50'], e['map50_std'])}{_ci(e, 'map50')}"
                     f" | {_fmt(e['mean_iou'], e['mean_iou_std'])}"
                     f" | {_fmt(e['drop_pct'], pct=True)}{_ci(e, 'drop_pct', pct=True)}"
                     f" | {_fmt(e['recovery'])}{_ci(e, 'recovery')} |")
        lines.append(line)
    return "\n".join(lines + _interval_notes(result) + _size_table(result)) + "\n"


def _ci(e: dict, key: str, pct: bool = False) -> str:
    ci = e.get(key + "_ci")
    if not ci:
        return ""
    d = 1 if pct else 3
    return f" [{round(ci[0], d) + 0.0:.{d}f}, {round(ci[1], d) + 0.0:.{d}f}]"


def _interval_notes(result: dict) -> list[str]:
    """Lines under the table: what the brackets are, and which rows lie within each other's
    mAP50-95 intervals (per backend; one line when every backend agrees)."""
    bt = result.get("bootstrap")
    if not bt:
        return []
    lines = ["", f"[lo, hi] = {100 * bt['level']:.0f} % bootstrap interval over test images "
             f"({bt['resamples']} resamples, seed {bt['seed']}, paired across rows; a row's "
             f"resampled mAP is the mean over its seeds, so the interval covers test-image "
             f"sampling, not calibration seeds)."]
    labels = {r["name"]: r["label"] for r in result["rows"]}
    per_b = {}
    for b in result["backends"]:
        pairs = []
        seen = set()
        for r in result["rows"]:
            for o in r["backends"][b].get("overlaps", []):
                k = tuple(sorted((r["name"], o)))
                if k not in seen:
                    seen.add(k)
                    pairs.append(f"{labels[r['name']]} ~ {labels[o]}")
        per_b[b] = pairs
    groups = {}
    for b, pairs in per_b.items():
        groups.setdefault(tuple(pairs), []).append(b)
    for pairs, bs in groups.items():
        lines.append(f"Rows within each other's mAP50-95 intervals ({', '.join(bs)}): "
                     + ("; ".join(pairs) if pairs else "none") + ".")
    return lines


def _size_table(result: dict) -> list[str]:
    """Markdown lines: FP32 (legalized) mask mAP50-95 per class and instance size; [] when
    the result has no by-area figures (an eval.json written before they existed)."""
    fp32 = next((r for r in result["rows"] if r["name"] == "fp32"), None)
    m = fp32["backends"][result["backends"][0]]["per_config"][0] if fp32 else {}
    if "by_area" not in m or "per_class_ap" not in m:
        return []

    def cell(v):
        return _fmt(None if v < 0 else v)

    ranges = list(m["by_area"])
    lines = ["", "## FP32 by class and size", "",
             f"Mask mAP50-95 of the {LABELS['fp32']} row by instance area (mask pixels, COCO "
             "area-range rules; – = no ground truth of that kind).", "",
             "| class | all | " + " | ".join(ranges) + " |", "|---|---|" + "---|" * len(ranges),
             "| all classes | " + " | ".join([cell(m["map50_95"])] + [cell(m["by_area"][r]["map50_95"])
                                             for r in ranges]) + " |"]
    for c, ap in m["per_class_ap"].items():
        lines.append(f"| {c} | " + " | ".join([cell(ap)] + [cell(m["by_area"][r]["per_class_ap"][c])
                                                             for r in ranges]) + " |")
    if "num_gt" in m:
        lines.append("| ground-truth instances | " + " | ".join(
            str(v) for v in [m["num_gt"]] + [m["by_area"][r]["num_gt"] for r in ranges]) + " |")
    return lines


def _require_matplotlib() -> None:
    """LscInputError before any work when matplotlib (the ``eval`` extra) is missing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise LscInputError("lsc eval draws predictions_lowlight.png with matplotlib, which is "
                            "not installed: pip install 'lsc[eval]'") from None


def plot_predictions(image: np.ndarray, panels, path: Path, title: str) -> None:
    """Input and each panel's masks (score >= VIS_CONF) overlaid, one colour per class."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = np.array([[1.0, 0.35, 0.1], [0.1, 0.6, 1.0], [0.3, 1.0, 0.3]], dtype=np.float32)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.6), squeeze=False)
    base = image.astype(np.float32) / 255.0
    for ax, (label, det) in zip(axes[0], panels):
        shown = base.copy()
        n = 0
        if det is not None:
            for k in np.flatnonzero(det.scores >= VIS_CONF):
                m = det.masks[k]
                shown[m] = 0.5 * shown[m] + 0.5 * colours[int(det.classes[k]) % len(colours)]
                n += 1
        ax.imshow(np.clip(shown, 0, 1))
        ax.set_title(label if det is None else f"{label}\n{n} masks", fontsize=7)
        ax.axis("off")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.savefig(path, dpi=110)
    plt.close(fig)
