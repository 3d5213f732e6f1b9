"""lsc.models.training: assigner, loss, raw outputs, data, and a tiny end-to-end train + export."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import onnx
import onnx.numpy_helper
import pytest
import torch

from lsc.data.lunar import write_dataset
from lsc.errors import LscInputError
from lsc.models.init import single_thread
from lsc.models.training.assigner import TaskAlignedAssigner
from lsc.models.training.boxes import anchor_grid, bbox_ciou
from lsc.models.training.data import Batch, LunarScenes, TrainSet, YoloSegFolder, collate, proto_masks
from lsc.models.training.loss import SegLoss
from lsc.models.training.outputs import raw_outputs
from lsc.models.training.train import TrainConfig, build_model, make_optimizer, train
from lsc.models.yolov8_seg import build_yolov8_seg


def tiny_model(seed: int = 0):
    return build_yolov8_seg("n", nc=2, act="hardswish", attention="additive", width=0.0625, seed=seed,
                            calib_size=64).train()


@pytest.fixture(scope="module")
def tiny_batch() -> Batch:
    src = LunarScenes("train", 4, 64)
    return collate([src[i] for i in range(4)])


def overfit_losses(batch: Batch, steps: int, seed: int = 0) -> list[float]:
    with single_thread():
        torch.manual_seed(seed)
        model = tiny_model(seed)
        cfg = TrainConfig(lr0=0.01)
        opt = make_optimizer(cfg, model)
        crit = SegLoss(2)
        losses = []
        for _ in range(steps):
            total, _items = crit(raw_outputs(model, batch.images), batch)
            opt.zero_grad()
            total.backward()
            opt.step()
            losses.append(float(total.detach()))
    return losses


# --- raw outputs ------------------------------------------------------------------------

def test_raw_outputs_decode_to_the_models_export_outputs():
    model = tiny_model().eval()
    x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    with torch.no_grad(), single_thread():
        out0, out1 = model(x)
        raw = raw_outputs(model, x)
    A = out0.shape[2]
    assert raw.distri.shape == (2, A, 64) and raw.scores.shape == (2, A, 2) and raw.coeffs.shape == (2, A, 32)
    assert raw.level_hw == [(8, 12), (4, 6), (2, 3)]
    anchors, stride = anchor_grid(raw.level_hw, raw.strides)
    boxes = SegLoss(2).decode(anchors, raw.distri) * stride
    xywh = torch.cat(((boxes[..., :2] + boxes[..., 2:]) / 2, boxes[..., 2:] - boxes[..., :2]), -1)
    torch.testing.assert_close(xywh.permute(0, 2, 1), out0[:, :4], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(raw.scores.sigmoid().permute(0, 2, 1), out0[:, 4:6])
    torch.testing.assert_close(raw.coeffs.permute(0, 2, 1), out0[:, 6:])
    torch.testing.assert_close(raw.protos, out1)


# --- assigner -----------------------------------------------------------------------------

ANCHORS = torch.tensor([[4.0, 4.0], [12.0, 4.0], [4.0, 12.0], [20.0, 20.0]])
GT = torch.tensor([[[0.0, 0.0, 16.0, 8.0], [16.0, 16.0, 24.0, 24.0]]])
PRED = torch.tensor([[[0.0, 0.0, 16.0, 8.0], [2.0, 0.0, 16.0, 8.0], [0.0, 8.0, 8.0, 16.0],
                      [16.0, 16.0, 24.0, 24.0]]])


def ciou_by_hand() -> float:
    """CIoU of [0,0,16,8] and [2,0,16,8]: IoU 112/128, centre distance² 1 over diagonal² 320,
    v = 4/π²·(atan(14/8) - atan(2))², α = v / (v - IoU + 1)."""
    iou = 112 / 128
    v = 4 / math.pi ** 2 * (math.atan(14 / 8) - math.atan(2.0)) ** 2
    return iou - 1 / 320 - v * v / (v - iou + 1)


def test_bbox_ciou_matches_the_formula():
    got = bbox_ciou(GT[0, 0], PRED[0, 1])
    assert abs(float(got) - ciou_by_hand()) < 1e-5
    assert abs(float(bbox_ciou(GT[0, 0], GT[0, 0])) - 1.0) < 1e-5


def test_assigner_hand_made_case():
    scores = torch.full((1, 4, 2), 0.5)
    labels = torch.tensor([[1, 0]])
    valid = torch.tensor([[True, True]])
    t_labels, t_boxes, t_scores, fg, t_idx = TaskAlignedAssigner(2)(scores, PRED, ANCHORS, labels, GT, valid)
    assert fg.tolist() == [[True, True, False, True]]
    assert t_idx[0, [0, 1, 3]].tolist() == [0, 0, 1]
    assert t_labels[0, [0, 1, 3]].tolist() == [1, 1, 0]
    torch.testing.assert_close(t_boxes[0, [0, 1, 3]], GT[0, [0, 0, 1]])
    # best anchor of each GT: score max IoU (1); anchor 1: (t1 / t0)·1 = CIoU^6 (same class score)
    expected = torch.tensor([[0.0, 1.0], [0.0, ciou_by_hand() ** 6], [0.0, 0.0], [1.0, 0.0]])
    torch.testing.assert_close(t_scores[0], expected, atol=1e-4, rtol=0)


def test_assigner_topk_and_overlap_resolution():
    scores = torch.full((1, 4, 2), 0.5)
    labels = torch.tensor([[1, 0]])
    valid = torch.tensor([[True, True]])
    _, _, _, fg, _ = TaskAlignedAssigner(2, topk=1)(scores, PRED, ANCHORS, labels, GT, valid)
    assert fg.tolist() == [[True, False, False, True]]
    # anchor 0 lies in both GTs; its box matches the second one better -> assigned there
    gt = torch.tensor([[[0.0, 0.0, 16.0, 8.0], [0.0, 0.0, 8.0, 8.0]]])
    pred = torch.tensor([[[0.0, 0.0, 8.0, 8.0]] * 4])
    _, t_boxes, _, fg, t_idx = TaskAlignedAssigner(2)(scores, pred, ANCHORS, labels, gt, valid)
    assert fg[0, 0] and int(t_idx[0, 0]) == 1
    # padding rows never take anchors
    _, _, t_scores, fg, _ = TaskAlignedAssigner(2)(scores, PRED, ANCHORS, labels, GT,
                                                  torch.tensor([[True, False]]))
    assert fg.tolist() == [[True, True, False, False]] and float(t_scores[0, 3].sum()) == 0.0


# --- loss ---------------------------------------------------------------------------------

def test_mask_loss_is_zero_for_a_perfect_prediction_and_large_for_a_wrong_one():
    ph = pw = 16
    gt = torch.zeros(1, 2, ph, pw)
    gt[0, 0, 2:6, 3:9] = 1.0
    gt[0, 1, 10:15, 8:12] = 1.0
    boxes_px = torch.tensor([[[12.0, 8.0, 36.0, 24.0], [32.0, 40.0, 48.0, 60.0]]])  # input 64x64, ratio 4
    protos = torch.zeros(1, 32, ph, pw)
    protos[0, :2] = 30.0 * (2 * gt[0] - 1)
    protos[0, 0, 12:, :] = 99.0  # outside instance 0's box: cropped away
    coeffs = torch.zeros(1, 3, 32)
    coeffs[0, 0, 0] = coeffs[0, 1, 1] = 1.0
    fg = torch.tensor([[True, True, False]])
    t_idx = torch.tensor([[0, 1, 0]])
    t_boxes = torch.cat((boxes_px, torch.zeros(1, 1, 4)), 1)
    good = SegLoss.mask_loss(fg, t_idx, t_boxes, coeffs, protos, gt, (64, 64))
    assert 0 <= float(good) < 1e-6
    bad = SegLoss.mask_loss(fg, t_idx, t_boxes, -coeffs, protos, gt, (64, 64))
    assert float(bad) > 20.0


def test_loss_is_finite_and_decreases_when_overfitting(tiny_batch):
    losses = overfit_losses(tiny_batch, 20)
    assert all(math.isfinite(v) for v in losses)
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3]), losses


def test_loss_without_ground_truth_is_finite_and_only_classification(tiny_batch):
    empty = Batch(tiny_batch.images[:1], torch.zeros(1, 0, dtype=torch.long), torch.zeros(1, 0, 4),
                  torch.zeros(1, 0, dtype=torch.bool), torch.zeros(1, 0, 16, 16))
    with single_thread():
        total, items = SegLoss(2)(raw_outputs(tiny_model(), empty.images), empty)
    total.backward()
    assert math.isfinite(float(total.detach())) and items[[0, 1, 3]].abs().sum() == 0 and items[2] > 0


def test_same_seed_gives_identical_losses(tiny_batch):
    assert overfit_losses(tiny_batch, 3) == overfit_losses(tiny_batch, 3)


# --- data ---------------------------------------------------------------------------------

def test_augmentation_is_seeded_and_keeps_boxes_on_masks():
    src = LunarScenes("train", 3, 64)
    aug = TrainSet(src, augment=True, seed=1)
    aug.set_epoch(2)
    a, b = aug[1], aug[1]
    assert np.array_equal(a.image, b.image) and np.array_equal(a.masks, b.masks)
    flipped = 0
    for epoch in range(6):
        aug.set_epoch(epoch)
        s = aug[1]
        flipped += int(np.array_equal(s.masks, src[1].masks[:, :, ::-1]))
        for m, box in zip(s.masks, s.boxes):
            rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
            assert box.tolist() == [cols[0], rows[0], cols[-1] + 1, rows[-1] + 1]
    assert 0 < flipped < 6
    assert not np.array_equal(TrainSet(src, augment=False)[1].image, aug[1].image)


def test_yolo_folder_loader_reproduces_the_generated_masks(tmp_path):
    write_dataset(tmp_path / "ds", {"train": 2}, size=(64, 64), seed=0, formats=("yolo",))
    disk = YoloSegFolder(tmp_path / "ds", "train", 64)
    gen = LunarScenes("train", 2, 64)
    for i in range(2):
        d, g = disk[i], gen[i]
        assert np.array_equal(d.image, g.image) and d.classes.tolist() == g.classes.tolist()
        inter = (d.masks & g.masks).sum((1, 2))
        union = (d.masks | g.masks).sum((1, 2))
        assert (inter / union).min() > 0.9


def test_collate_pads_targets_and_pools_masks():
    src = LunarScenes("train", 2, 64)
    s0, s1 = src[0], src[1]
    b = collate([s0, s1])
    M = max(len(s0.classes), len(s1.classes))
    assert b.images.shape == (2, 3, 64, 64) and b.masks.shape == (2, M, 16, 16)
    assert b.valid.sum(1).tolist() == [len(s0.classes), len(s1.classes)]
    np.testing.assert_array_equal(b.masks[1, :len(s1.classes)].numpy(), proto_masks(s1.masks))
    assert float(b.images.max()) <= 1.0


# --- end to end ---------------------------------------------------------------------------

def test_train_tiny_run_logs_checkpoints_resumes_and_exports(tmp_path):
    cfg = TrainConfig(out=str(tmp_path / "run"), imgsz=64, epochs=2, batch=4, train_images=4, val_images=2,
                      test_images=1, width=0.0625, val_every=1, threads=1, min_warmup_iters=1, seed=3)
    path = train(cfg, log=lambda s: None)
    model = onnx.load(str(path))
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [17]
    dims = [[d.dim_value for d in v.type.tensor_type.shape.dim] for v in model.graph.output]
    assert dims == [[1, 38, 84], [1, 32, 16, 16]]
    ops = {n.op_type for n in model.graph.node}
    assert "HardSwish" in ops and "Sigmoid" in ops and "GlobalAveragePool" in ops
    with open(tmp_path / "run" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["epoch"] for r in rows] == ["0", "1"] and all(r["val_map50_95"] != "" for r in rows)
    # resume with a time limit already spent: one batch of epoch 2, then validate and export
    cfg.resume, cfg.epochs, cfg.time_limit_min = True, 5, 1e-6
    train(cfg, log=lambda s: None)
    with open(tmp_path / "run" / "results.csv") as f:
        assert [r["epoch"] for r in csv.DictReader(f)] == ["0", "1", "2"]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["stopped_by_time_limit"] and summary["epochs_run"] == 3
    assert summary["onnx"]["bytes"] == (tmp_path / "run" / "model.onnx").stat().st_size
    assert set(summary["test"]) >= {"mask_map50_95", "mask_map50"}
    assert build_model(cfg).attention == "additive"


def _conv_weights(path) -> dict:
    m = onnx.load(str(path))
    convs = {n.input[1] for n in m.graph.node if n.op_type == "Conv"}
    return {t.name: onnx.numpy_helper.to_array(t) for t in m.graph.initializer if t.name in convs}


def test_init_weights_warm_starts_from_a_checkpoint(tmp_path):
    base = dict(imgsz=64, epochs=1, batch=4, train_images=4, val_images=2, test_images=0, width=0.0625,
                val_every=1, threads=1, min_warmup_iters=1)
    first = train(TrainConfig(out=str(tmp_path / "a"), seed=3, **base), log=lambda s: None)
    msgs = []
    # lr0 ~ 0 and a spent time limit: one batch, so the exported EMA is the loaded weights
    second = train(TrainConfig(out=str(tmp_path / "b"), seed=5, lr0=1e-12, time_limit_min=1e-6,
                               init_weights=str(tmp_path / "a" / "best.pt"), **base), log=msgs.append)
    fresh = train(TrainConfig(out=str(tmp_path / "c"), seed=5, lr0=1e-12, time_limit_min=1e-6, **base),
                  log=lambda s: None)
    assert any(m.startswith("initialized weights from") for m in msgs)
    a, b, c = _conv_weights(first), _conv_weights(second), _conv_weights(fresh)
    assert a.keys() == b.keys() == c.keys() and a
    assert all(np.allclose(a[k], b[k], rtol=0, atol=1e-6) for k in a)
    assert not all(np.allclose(a[k], c[k], rtol=0, atol=1e-3) for k in a)
    with pytest.raises(LscInputError, match="--init-weights: no checkpoint"):
        train(TrainConfig(out=str(tmp_path / "d"), init_weights=str(tmp_path / "nope.pt"), **base),
              log=lambda s: None)
