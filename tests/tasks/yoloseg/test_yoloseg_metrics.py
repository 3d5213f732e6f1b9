"""Mask mAP / mean IoU: our vectorized COCO evaluation equals pycocotools and faster-coco-eval."""

from __future__ import annotations

import numpy as np
import pytest

from lsc.errors import LscInputError
from lsc.tasks.yoloseg.detections import Detections
from lsc.tasks.yoloseg.metrics import coco_eval_masks, evaluate_masks, mask_iou
from lsc.tasks.yoloseg.postprocess import YoloSegPostprocessor
from lsc.tasks.yoloseg.synthetic import synthetic_raw_outputs

HW = (48, 64)


def blob(rng, H=HW[0], W=HW[1]):
    yy, xx = np.mgrid[:H, :W]
    cx, cy = rng.uniform(6, W - 6), rng.uniform(6, H - 6)
    rx, ry = rng.uniform(3, 12), rng.uniform(3, 12)
    return ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1


def dets(masks, classes, scores):
    masks = np.asarray(masks, dtype=bool).reshape((-1,) + HW)
    return Detections.from_arrays(np.zeros((len(masks), 4)), scores, classes, masks)


def make_case(name, rng, images=4):
    gts, preds = [], []
    for _ in range(images):
        K = int(rng.integers(1, 7))
        gm = np.stack([blob(rng) for _ in range(K)])
        gc = rng.integers(0, 3 if name == "multiclass" else 1, size=K)
        pm, pc = gm.copy(), gc.copy()
        if name == "shifted":
            pm = np.stack([np.roll(m, (int(rng.integers(-3, 4)), int(rng.integers(-3, 4))), axis=(0, 1)) for m in gm])
        elif name == "missing":
            keep = rng.random(K) < 0.5
            pm, pc = gm[keep], gc[keep]
        elif name == "false_positives":
            pm = np.concatenate([gm, np.stack([blob(rng) for _ in range(4)])])
            pc = np.concatenate([gc, np.zeros(4, dtype=gc.dtype)])
        elif name == "multiclass":
            extra = np.stack([np.roll(m, 2, axis=1) for m in gm])  # duplicates and wrong classes
            pm = np.concatenate([pm, extra, np.stack([blob(rng) for _ in range(3)])])
            pc = np.concatenate([pc, rng.integers(0, 4, size=K), rng.integers(0, 4, size=3)])
        scores = rng.random(len(pc)).astype(np.float32)
        if name == "ties":
            scores = (rng.integers(1, 3, size=len(pc)) / 4).astype(np.float32)
            pm = np.concatenate([pm, pm])
            pc = np.concatenate([pc, pc])
            scores = np.concatenate([scores, scores])
        gts.append((gm, gc))
        preds.append(dets(pm, pc, scores))
    if name == "multiclass":  # an image with neither, and one with predictions only
        gts.append((np.zeros((0,) + HW, bool), np.zeros(0, np.int64)))
        preds.append(dets(np.zeros((0,) + HW), [], []))
        gts.append((np.zeros((0,) + HW, bool), np.zeros(0, np.int64)))
        preds.append(dets(np.stack([blob(rng)]), [2], [0.99]))
    return gts, preds


CASES = ["perfect", "shifted", "missing", "false_positives", "multiclass", "ties"]
SIZE_RANGES = {"area<64": (0, 63), "64<=area<256": (64, 255), "area>=256": (256, 1e10)}
# closed [lo, hi] pixel ranges: lsc eval's size buckets, COCO's small (nearly every instance
# here), and ranges that keep a few instances, only those of one exact area, or none
AREA_RANGES = {**SIZE_RANGES, "coco_small": (0, 32**2), "narrow": (40, 50), "point": (100, 100),
               "beyond_frame": (5000, 1e10)}


def assert_same_figures(ours: dict, ref: dict, tol: float = 1e-12):
    """One area range of ``MaskMetrics.by_area`` against a library's ``coco_eval_masks``."""
    assert abs(ours["map50_95"] - ref["mask_map50_95"]) <= tol
    assert abs(ours["map50"] - ref["mask_map50"]) <= tol
    assert sorted(ours["per_class_ap"]) == sorted(ref["per_class_ap"])
    for c, ap in ours["per_class_ap"].items():
        assert abs(ap - ref["per_class_ap"][c]) <= tol


def ellipse(cx, cy, rx, ry, H=HW[0], W=HW[1]):
    yy, xx = np.mgrid[:H, :W]
    return ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1


def log_uniform_radii(rng):
    return np.exp(rng.uniform(np.log(1.2), np.log(16), 2))


def sized_case(rng, images=5, nc=2):
    """Instances of ~4 to ~800 px (some cut by the frame), 30 % with a larger twin at the
    same place (areas on both sides of a bound, one prediction overlapping both), 0-2
    resized / shifted predictions per instance, some of the wrong class, false positives of
    any size, and tied scores in some images."""
    gts, preds = [], []
    for _ in range(images):
        K = int(rng.integers(0, 9))
        par = [(rng.uniform(0, HW[1]), rng.uniform(0, HW[0]), *log_uniform_radii(rng)) for _ in range(K)]
        par += [(cx, cy, rx * s, ry * s) for (cx, cy, rx, ry), s in zip(par, rng.uniform(1.05, 1.5, K))
                if rng.random() < 0.3]
        par = [q for q in par if ellipse(*q).any()]
        gm = np.stack([ellipse(*q) for q in par]) if par else np.zeros((0,) + HW, bool)
        gc = rng.integers(0, nc, size=len(par))
        pm, pc = [], []
        for (cx, cy, rx, ry), c in zip(par, gc.tolist()):
            for _ in range(int(rng.integers(0, 3))):
                sx, sy = rng.uniform(0.7, 1.4, 2)
                pm.append(ellipse(cx + rng.normal(0, 1.5), cy + rng.normal(0, 1.5), rx * sx, ry * sy))
                pc.append(c if rng.random() < 0.85 else int(rng.integers(0, nc)))
        for _ in range(int(rng.integers(0, 4))):
            pm.append(ellipse(rng.uniform(0, HW[1]), rng.uniform(0, HW[0]), *log_uniform_radii(rng)))
            pc.append(int(rng.integers(0, nc)))
        if rng.random() < 0.3:
            scores = (rng.integers(1, 9, size=len(pc)) / 8).astype(np.float32)
        else:
            scores = rng.random(len(pc)).astype(np.float32)
        gts.append((gm, gc))
        preds.append(dets(np.array(pm, dtype=bool).reshape((-1,) + HW), pc, scores))
    return gts, preds


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("backend", ["pycocotools", "faster_coco_eval"])
def test_matches_coco_libraries(name, backend):
    rng = np.random.default_rng(CASES.index(name))
    gts, preds = make_case(name, rng)
    ours = evaluate_masks(gts, preds)
    ref = coco_eval_masks(gts, preds, backend=backend)
    assert abs(ours.map50_95 - ref["mask_map50_95"]) < 1e-6
    assert abs(ours.map50 - ref["mask_map50"]) < 1e-6
    if name == "perfect":
        assert ours.map50_95 == pytest.approx(1.0) and ours.mean_iou == 1.0
    else:
        assert ours.map50_95 < 1.0
    by_area = evaluate_masks(gts, preds, area_ranges=SIZE_RANGES).by_area
    for r, rng in SIZE_RANGES.items():
        assert_same_figures(by_area[r], coco_eval_masks(gts, preds, backend=backend, area_range=rng))


def test_postprocessor_output_matches_coco():
    """Real post-processor output scored against perturbed ground truth built from it."""
    hw = (96, 96)
    pp = YoloSegPostprocessor(hw, 3)
    rng = np.random.default_rng(7)
    gts, preds = [], []
    for seed in range(3):
        d = pp(*synthetic_raw_outputs(hw, num_classes=3, num_objects=5, cluster=6, seed=seed)).copy()
        keep = rng.random(len(d)) < 0.7
        gm = np.stack([np.roll(m, int(rng.integers(-2, 3)), axis=1) for m in d.masks[keep]])
        gts.append((gm, d.classes[keep]))
        preds.append(d)
    ours = evaluate_masks(gts, preds)
    ref = coco_eval_masks(gts, preds)
    assert abs(ours.map50_95 - ref["mask_map50_95"]) < 1e-6 and abs(ours.map50 - ref["mask_map50"]) < 1e-6


def test_mean_iou_of_matched_instances():
    a = np.zeros((1,) + HW, bool)
    a[0, 10:20, 10:20] = True  # 100 px
    b = np.zeros_like(a)
    b[0, 10:20, 12:22] = True  # overlap 80, union 120
    m = evaluate_masks([(a, np.array([0]))], [dets(b, [0], [0.9])])
    assert m.num_matched == 1 and m.mean_iou == pytest.approx(80 / 120)
    np.testing.assert_allclose(mask_iou(b, np.concatenate([a, np.zeros_like(a)])), [[80 / 120, 0.0]])


def test_no_ground_truth_and_bad_input():
    empty = (np.zeros((0,) + HW, bool), np.zeros(0, np.int64))
    m = evaluate_masks([empty], [dets(np.zeros((1,) + HW), [0], [0.5])])
    assert m.map50_95 == -1.0 and m.map50 == -1.0
    with pytest.raises(LscInputError):
        evaluate_masks([empty, empty], [dets(np.zeros((0,) + HW), [], [])])
    with pytest.raises(LscInputError):
        evaluate_masks([(np.zeros((1, 8, 8), bool), np.array([0]))], [dets(np.zeros((1,) + HW), [0], [0.5])])


@pytest.mark.parametrize("backend", ["pycocotools", "faster_coco_eval"])
def test_area_ranges_match_coco_libraries(backend):
    """By-area figures equal the library's with params.areaRng set, over random scenes."""
    for seed in range(10):
        gts, preds = sized_case(np.random.default_rng(100 + seed))
        ours = evaluate_masks(gts, preds, area_ranges=AREA_RANGES)
        areas = np.concatenate([gm.sum(axis=(1, 2)) for gm, _ in gts])
        for r, (lo, hi) in AREA_RANGES.items():
            ref = coco_eval_masks(gts, preds, backend=backend, area_range=(lo, hi))
            assert_same_figures(ours.by_area[r], ref)
            assert ours.by_area[r]["num_gt"] == int(np.count_nonzero((areas >= lo) & (areas <= hi)))
            assert ours.by_area[r]["area_range"] == (lo, hi)
        assert ours.by_area["beyond_frame"]["map50_95"] == -1.0 and ours.by_area["beyond_frame"]["num_gt"] == 0
        assert sum(ours.by_area[r]["num_gt"] for r in SIZE_RANGES) == ours.num_gt == areas.size


def test_area_ranges_leave_the_main_figures_unchanged():
    gts, preds = sized_case(np.random.default_rng(3))
    plain = evaluate_masks(gts, preds)
    ranged = evaluate_masks(gts, preds, area_ranges={**AREA_RANGES, "everything": (0, 1e10)})
    assert plain.by_area == {} and "by_area" not in plain.as_dict()
    assert (ranged.map50_95, ranged.map50, ranged.mean_iou, ranged.per_class_ap) == (
        plain.map50_95, plain.map50, plain.mean_iou, plain.per_class_ap)
    every = ranged.by_area["everything"]
    assert (every["map50_95"], every["map50"], every["per_class_ap"], every["num_gt"]) == (
        plain.map50_95, plain.map50, plain.per_class_ap, plain.num_gt)
    d = ranged.as_dict()["by_area"]["narrow"]
    assert d["mask_map50_95"] == ranged.by_area["narrow"]["map50_95"] and d["area_range"] == [40.0, 50.0]


def test_area_range_ignore_rules():
    """Hand-built: a regular ground truth is preferred to an ignored one of higher IoU, a
    prediction matched to an ignored one is ignored, and so is an unmatched one outside
    the range (the numbers follow from the rules; pycocotools agrees)."""
    a = np.zeros((2,) + HW, bool)
    a[0, 10:20, 10:20] = True  # A: 100 px
    a[1, 10:18, 10:17] = True  # B: 56 px, inside A
    p = np.zeros((2,) + HW, bool)
    p[0, 30:40, 40:50] = True  # Q: 100 px far from both, best score
    p[1, 10:18, 10:18] = True  # P: 64 px; IoU 0.64 with A, 0.875 with B
    gts, preds = [(a, np.array([0, 0]))], [dets(p, [0, 0], [0.9, 0.8])]
    m = evaluate_masks(gts, preds, area_ranges={"small": (0, 63), "medium": (64, 255)})
    # small: A ignored, Q (unmatched, 100 px) ignored; P takes B up to t = 0.85 -> 8 of 10
    # thresholds at precision 1 (an FP-counted Q would halve them)
    assert m.by_area["small"]["num_gt"] == 1
    assert m.by_area["small"]["map50_95"] == pytest.approx(0.8, abs=1e-12)
    assert m.by_area["small"]["map50"] == pytest.approx(1.0, abs=1e-12)
    # medium: B ignored; P takes A (IoU 0.64) although B is better, so TP at t <= 0.60
    # behind Q's FP (precision 0.5); from 0.65 to 0.85 P takes B and is ignored
    assert m.by_area["medium"]["map50_95"] == pytest.approx(0.15, abs=1e-12)
    assert m.by_area["medium"]["map50"] == pytest.approx(0.5, abs=1e-12)
    for r, rng in (("small", (0, 63)), ("medium", (64, 255))):
        assert_same_figures(m.by_area[r], coco_eval_masks(gts, preds, area_range=rng))


def test_bad_area_ranges():
    gts, preds = make_case("perfect", np.random.default_rng(0), images=1)
    for bad in ([(0, 10)], {"x": (10, 0)}, {"x": (0,)}, {"x": "ab"}, {"": (0, 1)}, {"x": (float("nan"), 1)}):
        with pytest.raises(LscInputError):
            evaluate_masks(gts, preds, area_ranges=bad)
