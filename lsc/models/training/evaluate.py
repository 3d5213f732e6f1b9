"""Mask mAP of a torch model or an exported ONNX model on a source of Samples.

Both run batch-1-equivalent post-processing (``lsc.tasks.yoloseg.YoloSegPostprocessor``,
conf 0.001, IoU 0.7, at most 100 detections: COCO's maxDets) on ``output0``/``output1``
and score with ``lsc.tasks.yoloseg.evaluate_masks`` (COCO mask mAP50-95, mAP50).
Images are fed as float32 RGB in [0, 1], NCHW (what ``LunarSource`` feeds the compiler).
"""

from __future__ import annotations

import numpy as np
import torch

from lsc.tasks.yoloseg import MaskMetrics, YoloSegPostprocessor, evaluate_masks

CONF, IOU, MAX_DET = 0.001, 0.7, 100


def _frames(source, batch: int):
    for start in range(0, len(source), batch):
        samples = [source[i] for i in range(start, min(start + batch, len(source)))]
        x = np.stack([s.image for s in samples]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        yield samples, np.ascontiguousarray(x)


def _score(source, run, nc: int, batch: int) -> MaskMetrics:
    post = None
    gts, preds = [], []
    for samples, x in _frames(source, batch):
        out0, out1 = run(x)
        if post is None:
            post = YoloSegPostprocessor(x.shape[2:], nc, num_masks=out1.shape[1], proto_hw=out1.shape[2:],
                                        max_det=MAX_DET, conf_thres=CONF, iou_thres=IOU)
        for j, s in enumerate(samples):
            preds.append(post(out0[j:j + 1], out1[j:j + 1]).copy())
            gts.append((s.masks, s.classes))
    return evaluate_masks(gts, preds, max_dets=MAX_DET)


@torch.no_grad()
def evaluate_model(model: torch.nn.Module, source, nc: int, batch: int = 8) -> MaskMetrics:
    """Mask metrics of ``model`` (put in eval mode; restored afterwards) on ``source``."""
    was_training = model.training
    model.eval()
    try:
        def run(x):
            o0, o1 = model(torch.from_numpy(x))
            return np.ascontiguousarray(o0.numpy()), np.ascontiguousarray(o1.numpy())
        return _score(source, run, nc, batch)
    finally:
        model.train(was_training)


def evaluate_onnx(path, source, nc: int) -> MaskMetrics:
    """Mask metrics of the ONNX model at ``path`` (ONNX Runtime CPU, batch 1) on ``source``."""
    from lsc.ir.ort import make_session

    sess = make_session(str(path), threads=torch.get_num_threads())
    name = sess.get_inputs()[0].name

    def run(x):
        outs = [sess.run(None, {name: x[j:j + 1]}) for j in range(x.shape[0])]
        return np.concatenate([o[0] for o in outs]), np.concatenate([o[1] for o in outs])
    return _score(source, run, nc, 1)
