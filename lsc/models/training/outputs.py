"""Pre-decode ("training-mode") outputs of ``lsc.models.yolov8_seg.YOLOv8Seg``.

The model's ``forward`` returns the export form (decoded boxes, sigmoid scores), which
the loss cannot use: DFL needs the per-side distribution logits and BCE needs the class
logits. ``raw_outputs`` runs the unmodified ``forward`` once with forward hooks on the
head's final layers and returns what they produced:

- ``head.cv2[i]`` (B, 4·reg_max, h_i, w_i) box-distribution logits per level,
- ``head.cv3[i]`` (B, nc, h_i, w_i) class logits,
- ``head.cv4[i]`` (B, nm, h_i, w_i) mask coefficients,
- ``head.proto``  (B, nm, H/4, W/4) prototypes.

Levels are flattened row-major and concatenated in stride order (8, 16, 32), the same
anchor order as ``output0``. The decode the forward also computes (DFL expectation,
dist2bbox) costs a few element-wise ops on the head tensors and is discarded.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lsc.models.yolov8_seg import STRIDES, YOLOv8Seg


@dataclass
class RawOutputs:
    """Head outputs, anchors last flattened to (B, A, ·)."""

    distri: torch.Tensor          # (B, A, 4 * reg_max) logits
    scores: torch.Tensor          # (B, A, nc) logits
    coeffs: torch.Tensor          # (B, A, nm)
    protos: torch.Tensor          # (B, nm, ph, pw)
    level_hw: list[tuple[int, int]]
    strides: tuple[int, ...] = STRIDES


def _flat(ts: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat([t.flatten(2) for t in ts], 2).permute(0, 2, 1).contiguous()


def raw_outputs(model: YOLOv8Seg, images: torch.Tensor) -> RawOutputs:
    """Run ``model(images)`` and return the head's pre-decode outputs (module docstring)."""
    head = model.head
    box: dict[int, torch.Tensor] = {}
    cls: dict[int, torch.Tensor] = {}
    coef: dict[int, torch.Tensor] = {}
    proto: list[torch.Tensor] = []

    def keep(store, i):
        def hook(_m, _inp, out):
            store[i] = out
        return hook

    hooks = []
    for i in range(head.nl):
        hooks.append(head.cv2[i][-1].register_forward_hook(keep(box, i)))
        hooks.append(head.cv3[i][-1].register_forward_hook(keep(cls, i)))
        hooks.append(head.cv4[i][-1].register_forward_hook(keep(coef, i)))
    hooks.append(head.proto.register_forward_hook(lambda _m, _i, out: proto.append(out)))
    try:
        model(images)
    finally:
        for h in hooks:
            h.remove()
    levels = range(head.nl)
    return RawOutputs(
        distri=_flat([box[i] for i in levels]),
        scores=_flat([cls[i] for i in levels]),
        coeffs=_flat([coef[i] for i in levels]),
        protos=proto[0],
        level_hw=[(int(box[i].shape[2]), int(box[i].shape[3])) for i in levels],
    )
