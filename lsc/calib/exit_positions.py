"""DPU exit positions scored on what the CPU makes of them (docs/calibration.md, "Exit
positions").

MinMSE picks a tensor's position from its own histogram. For a tensor the DPU hands to a
CPU node (a DPU exit) that is the wrong objective whenever the CPU applies a nonlinearity:
a YOLO head's class logits reach far below zero on background anchors and MinMSE covers
that range with a coarse step, while the sigmoid that follows only resolves logits within a
few units of zero, so scores near the decision threshold are rounded coarsely and clipping
the background costs nothing.

For each position group with a member read by a CPU node, in graph order:

- the *CPU region* is the float model from the DPU exits (and the graph inputs a CPU node
  reads) to the graph outputs that CPU nodes produce, run in ONNX Runtime;
- it runs on the float taps of ``samples`` calibration images with only this group's members
  fake-quantized at the candidate position (every other exit float, so a group is scored on
  its own effect); the score is ``Σ_outputs ‖y_q − y‖² / ‖y‖²``, except for a YOLOv8 head
  (``lsc.tasks.yoloseg.layout``), where it is summed per branch of ``output0`` (boxes,
  class scores, mask coefficients) and each anchor's squared error is weighted by its best
  class score, the larger of the float and the candidate's: the background anchors, most of
  the rows, decide no detection, and an unweighted error let them pick a finer box
  position that clips the confident anchors' DFL logits (docs/calibration.md);
- the candidates are the current position plus ``STEPS``, each turned into a full assignment
  by ``qdq.positions_from_groups`` (the same shift and activation rules as MinMSE) and allowed
  only when that keeps it and moves no other group
  (``position_refine.candidate``);
- the best candidate is kept when it lowers the score by more than ``min_gain`` (relative).

A DPU output that is itself a graph output (a YOLOv8-seg model's prototypes) has no consumer
in the graph and keeps its MinMSE position. (Scoring the prototypes on the masks the
post-processor makes of them was tried and measured worse on val; docs/calibration.md.)

One pass, at most ``len(STEPS)`` candidates per group, deterministic (graph order, ties keep
the current position).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
import onnx
from onnx import utils as onnx_utils

from lsc.calib import qdq
from lsc.calib.position_refine import candidate, fake_quant, rel_sq, taps
from lsc.ir.graph import consumers
from lsc.ir.ort import make_session
from lsc.tasks.yoloseg.layout import YoloLayout, yolo_layout

STEPS = (-1, 1, 2, 3)


@dataclass(frozen=True)
class ExitConfig:
    samples: int = 8            # calibration images the CPU region is scored on
    min_gain: float = 1e-3      # relative score drop a change must bring
    threads: int = 1


@dataclass(frozen=True)
class _Region:
    session: object
    inputs: tuple[str, ...]     # what the tail reads and does not make (the exits among them)
    outputs: tuple[str, ...]    # graph outputs produced on the CPU
    layout: YoloLayout | None = None   # a YOLOv8 head's output0 among them


def tail_nodes(model: onnx.ModelProto, plan: qdq.QuantPlan) -> list[onnx.NodeProto]:
    """CPU nodes from which no DPU node is reachable (the decode tail), in graph order."""
    cons = consumers(model.graph)
    tail: set[str] = set()
    for n in reversed(model.graph.node):        # ONNX graphs are topologically sorted
        if n.name not in plan.dpu_nodes and all(
                c.name in tail for o in n.output for c in cons.get(o, [])):
            tail.add(n.name)
    return [n for n in model.graph.node if n.name in tail]


def exit_tensors(model: onnx.ModelProto, plan: qdq.QuantPlan) -> list[str]:
    """Quantized tensors (``plan.observed``) read only by tail CPU nodes (not by the DPU, not
    by CPU nodes that feed the DPU again, not graph outputs), in graph order: their position
    changes nothing but what the tail computes."""
    cons = consumers(model.graph)
    tail = {n.name for n in tail_nodes(model, plan)}
    outs = {o.name for o in model.graph.output}
    return [t for t in dict.fromkeys(plan.observed) if t not in outs and cons.get(t)
            and all(n.name in tail for n in cons[t])]


def place(model: onnx.ModelProto, plan: qdq.QuantPlan, pos: qdq.Positions, method: str,
          rules, feeds: Iterable[dict], cfg: ExitConfig = ExitConfig(),
          log: Callable[[str], None] | None = None) -> tuple[qdq.Positions, dict | None]:
    """(positions with every exit group placed on its CPU region's error, report section
    ``quantization.exit_positions``), or (``pos``, None) when no quantized tensor is read
    on the CPU."""
    t0 = time.perf_counter()
    exits = exit_tensors(model, plan)
    if not exits:
        return pos, None
    region = _region(model, plan, cfg.threads)
    if region is None:
        return pos, None
    region = _with_layout(model, region)
    feeds = list(feeds)[: cfg.samples]
    tap = _taps(model, region.inputs, feeds, cfg.threads)
    ref = _run(region, {t: tap[t] for t in region.inputs})
    members = plan.groups.groups(plan.observed)
    scorers = {}
    for r in dict.fromkeys(plan.groups.find(t) for t in exits):
        mine = [t for t in members[r] if t in region.inputs]
        scorers[r] = (lambda p, mine=mine: _score(region, tap, ref, mine, p))
    cur, changes, blocked = _search(model, plan, pos, scorers, method, rules, cfg.min_gain)
    out = qdq.Positions(cur.act, cur.weight, cur.const, list(pos.adjustments) + [
        f"{c['group']}: position {c['from']} → {c['to']} (exit position, scored on the CPU "
        f"region's outputs)" for c in changes]) if changes else pos
    section = {"samples": len(feeds), "groups": len(scorers), "placed": list(scorers),
               "changed": len(changes),
               "objective": "yolo-score-weighted" if region.layout else "relative-l2",
               "blocked_candidates": blocked,
               "region_outputs": list(region.outputs),
               "changes": changes, "seconds": round(time.perf_counter() - t0, 3)}
    if log:
        log(f"quantization: exit positions changed {len(changes)} of {len(scorers)} DPU-exit "
            f"groups (scored on the CPU region's outputs) in {section['seconds']:.1f} s")
    return out, section


def _search(model, plan, pos, scorers, method, rules, min_gain):
    """(assignment, changes, blocked candidates): each group of ``scorers`` (root → score of
    a full assignment) in order, moved by the best allowed step of ``STEPS`` that lowers its
    score by more than ``min_gain`` (relative)."""
    members = plan.groups.groups(plan.observed)
    wbase = qdq.base_weight_positions(plan, model, method)
    gpos = {r: pos.act[members[r][0]] for r in members}
    cur = qdq.positions_from_groups(plan, model, gpos, method, rules, wbase)
    changes, blocked = [], 0
    for r, score in scorers.items():
        base = score(cur)
        best, best_err = None, base
        for d in STEPS:
            cand = candidate(plan, model, gpos, r, members[r], d, method, rules, wbase, cur)
            if cand is None:
                blocked += 1
                continue
            e = score(cand)
            if e < best_err and e < base * (1.0 - min_gain):
                best, best_err = (d, cand), e
        if best is not None:
            d, cur = best
            changes.append({"group": r, "from": gpos[r], "to": gpos[r] + d,
                            "error_before": base, "error_after": best_err})
            gpos[r] += d
    return cur, changes, blocked


def _region(model, plan, threads) -> _Region | None:
    """The float sub-model of the tail nodes: from every tensor they read and do not make
    (the exits, graph inputs, other float values) to the graph outputs they make; None when
    they make none."""
    tail = tail_nodes(model, plan)
    made = {o for n in tail for o in n.output}
    outputs = tuple(o.name for o in model.graph.output if o.name in made)
    if not outputs:
        return None
    inits = {i.name for i in model.graph.initializer}
    inputs = tuple(dict.fromkeys(t for n in tail for t in n.input
                                 if t and t not in made and t not in inits))
    sub = onnx_utils.Extractor(model).extract_model(list(inputs), list(outputs))
    return _Region(make_session(sub, threads=threads), inputs, outputs)


def _taps(model, names, feeds, threads) -> dict[str, np.ndarray]:
    """Float values of ``names`` on ``feeds`` (a graph input straight from the feed)."""
    fed = {i.name for i in model.graph.input}
    got = taps(model, [t for t in names if t not in fed], feeds, threads) \
        if any(t not in fed for t in names) else {}
    got.update({t: np.stack([f[t] for f in feeds]) for t in names if t in fed})
    return got


def _run(region: _Region, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
    """The region's outputs per image, stacked (``feed``'s arrays carry the images first)."""
    n = next(iter(feed.values())).shape[0]
    per = [region.session.run(list(region.outputs), {k: v[i] for k, v in feed.items()})
           for i in range(n)]
    return [np.stack([p[j] for p in per]) for j in range(len(region.outputs))]


def _with_layout(model, region: _Region) -> _Region:
    """``region`` with the YOLOv8 layout of the model's outputs (read from their static
    shapes, all of them: a segmenter's prototypes may leave the DPU directly), when its
    ``output0`` is produced in the region."""
    shapes = {}
    for o in model.graph.output:
        dims = [d.dim_value for d in o.type.tensor_type.shape.dim]
        if not dims or not all(dims):
            return region
        shapes[o.name] = np.empty(dims, np.float32)
    shp = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    hw = tuple(shp[2:4]) if len(shp) == 4 and all(shp[2:4]) else None
    lay = yolo_layout(shapes, hw)
    if lay is None or lay.output0 not in region.outputs:
        return region
    return _Region(region.session, region.inputs, region.outputs, lay)


def _score(region, tap, ref, mine, pos) -> float:
    feed = {t: (fake_quant(tap[t], pos.act[t]) if t in mine else tap[t]) for t in region.inputs}
    got = _run(region, feed)
    if region.layout is None:
        return float(sum(rel_sq(y, r) for y, r in zip(got, ref)))
    total = 0.0
    for name, y, r in zip(region.outputs, got, ref):
        total += (_weighted(y, r, region.layout) if name == region.layout.output0
                  else rel_sq(y, r))
    return float(total)


def _weighted(y: np.ndarray, r: np.ndarray, lay: YoloLayout) -> float:
    """Σ over output0's branches of the score-weighted relative squared error (module doc);
    ``y`` / ``r``: (images, 1, 4 + nc + nm, anchors)."""
    y, r = y.astype(np.float64), r.astype(np.float64)
    cls = slice(4, 4 + lay.nc)
    w = np.maximum(y[:, :, cls].max(axis=2, keepdims=True), r[:, :, cls].max(axis=2,
                                                                          keepdims=True))
    total = 0.0
    for rows in (slice(0, 4), cls, slice(4 + lay.nc, 4 + lay.nc + lay.nm)):
        if rows.stop <= rows.start:
            continue
        d = float((w * np.square(y[:, :, rows] - r[:, :, rows])).sum())
        e = float((w * np.square(r[:, :, rows])).sum())
        total += d / e if e > 0 else d
    return total
