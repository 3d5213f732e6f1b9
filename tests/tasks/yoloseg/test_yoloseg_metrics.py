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
