"""Where a YOLOv8 export keeps what: the head's output layout and its branches.

- ``yolo_layout(outputs, input_hw)``: a ``YoloLayout`` when one feed's outputs look like an
  ultralytics YOLOv8 export, else None. Segmentation: a 3-D ``(1, 4 + nc + nm, A)`` and a
  4-D ``(1, nm, h, w)`` output. Detection: one 3-D ``(1, 4 + nc, A)`` output and no 4-D
  one, with ``A`` the anchor count of ``input_hw`` at strides 8, 16, 32 (``anchor_count``),
  so that an arbitrary 3-D output is not taken for a detector.
- ``branches(out, layout)``: one feed's outputs split by rows of ``output0``: ``box``
  (rows 0-3, ``cx, cy, w, h`` in pixels), ``cls`` (the nc sigmoid scores), ``mask_coef``
  (the nm rows after them, segmentation only) and ``proto`` (``output1``). Without a
  layout, the outputs themselves.

Read by the legalizing passes' fidelity (``lsc.passes.fidelity``) and by the DPU-exit
position placement (``lsc.calib.exit_positions``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lsc.tasks.yoloseg.postprocess import anchor_count


@dataclass(frozen=True)
class YoloLayout:
    """Which outputs hold what: ``output0`` rows 0-3 boxes, then ``nc`` class scores, then
    ``nm`` mask coefficients; ``proto`` the (1, nm, h, w) prototypes (None: a detector)."""

    output0: str
    proto: str | None
    nc: int
    nm: int

    @property
    def task(self) -> str:
        return "segment" if self.proto is not None else "detect"


def yolo_layout(outputs: dict[str, np.ndarray], input_hw: tuple[int, int] | None = None
                ) -> YoloLayout | None:
    """The YOLOv8 layout of one feed's outputs (module docstring), or None."""
    three = [(n, v.shape) for n, v in outputs.items() if v.ndim == 3 and v.shape[0] == 1]
    four = [(n, v.shape) for n, v in outputs.items() if v.ndim == 4 and v.shape[0] == 1]
    for n0, s0 in three:
        for n1, s1 in four:
            nm = s1[1]
            if s0[1] > 4 + nm:
                return YoloLayout(n0, n1, int(s0[1] - 4 - nm), int(nm))
    if four or len(three) != 1 or input_hw is None:
        return None
    n0, s0 = three[0]
    if s0[1] > 4 and s0[2] == anchor_count(tuple(input_hw)):
        return YoloLayout(n0, None, int(s0[1] - 4), 0)
    return None


def branches(out: dict[str, np.ndarray], layout: YoloLayout | None) -> dict[str, np.ndarray]:
    """The head branches of one feed's outputs (the outputs themselves without a layout)."""
    if layout is None:
        return out
    n0, nc = layout.output0, layout.nc
    o0 = out[n0]
    parts = {f"{n0}[box]": o0[:, :4], f"{n0}[cls]": o0[:, 4:4 + nc]}
    if layout.nm:
        parts[f"{n0}[mask_coef]"] = o0[:, 4 + nc:]
    if layout.proto is not None:
        parts[f"{layout.proto}[proto]"] = out[layout.proto]
    return parts
