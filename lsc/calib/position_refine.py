"""Output-aware fix positions: after MinMSE, try ±1 on each position group, scored on the
error of the block that consumes it (docs/calibration.md, "Output-aware refinement").

MinMSE picks each group's position from that tensor's own histogram. What matters is the
error the tensor's rounding and clipping cause downstream, so for each group ``G`` (the
tensors that share one position: a Concat's inputs and output, pass-through ops), in graph
order:

- its *block* is every DPU node that reads a member of ``G`` and writes outside ``G`` (with
  its fused activation), whose outputs are the block's outputs; a member read by a CPU node
  or that is a graph output is a block output itself (its own rounding error);
- the block runs in ONNX Runtime on the float model's taps of ``samples`` calibration images:
  every input fake-quantized at its position (``G``'s members at the candidate one; Q/DQ's
  half-to-even rounding, [-128, 127]), weights and constants at their int8 positions (STD_ROUND),
  biases int32 at ``wpos + ipos``; each output fake-quantized at its position;
- the score is ``Σ_outputs ‖y_q − y‖² / ‖y‖²`` against the float taps (inputs other than
  ``G``'s are at their own positions, so a block sees only its own quantization, not the
  upstream error);
- the candidates are ``p − 1`` and ``p + 1``, each turned into a full assignment by
  ``qdq.positions_from_groups`` (the eltwise alignment, the conv shift_cut / accumulator
  rules and the backend's activation rules); a candidate is *allowed* when that assignment
  keeps it and changes no other group's position (weights may move with it);
- a candidate is kept only when its score is below the current one by more than
  ``min_gain`` (relative); the best of the two wins.

One pass over the groups (``rounds``, at most ``MAX_ROUNDS``), so the work is bounded:
≤ 2 candidates per group and round. With a ``score`` callback (the end-to-end held-out
output error of a full assignment), the refined assignment is kept only if it does not
raise that error over the MinMSE one (``reverted`` otherwise). Deterministic: groups in graph
order, ties keep the current position, every sum in float64.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from lsc.calib import fixpos, qdq
from lsc.errors import LscInputError
from lsc.ir.graph import consumers, initializer_map
from lsc.ir.ort import make_session, with_outputs

MAX_ROUNDS = 4
_PRIVATE = "__block"
STEPS = (-1, 1)


@dataclass(frozen=True)
class RefineConfig:
    samples: int = 4            # calibration images the blocks are scored on
    rounds: int = 1             # passes over the groups (≤ MAX_ROUNDS)
    min_gain: float = 1e-3      # relative score drop a change must bring
    threads: int = 1


@dataclass
class _Block:
    """The consumer block of one group: a small float ONNX model whose quantized operands
    (activations, weights, biases, constants) are graph inputs."""

    session: object | None
    act_inputs: list[str]                        # float tensors read (fake-quantized)
    weights: list[tuple[str, str]]               # (input name, conv node)
    biases: list[tuple[str, str]]                # (input name, conv node)
    consts: list[tuple[str, str, int]]           # (input name, node, input index)
    outputs: list[str]                           # block outputs (quantized at their position)
    own: list[str] = field(default_factory=list)  # members scored on their own rounding


def fake_quant(x: np.ndarray, pos: int) -> np.ndarray:
    """QuantizeLinear → DequantizeLinear at scale 2^-pos (half to even, int8 saturation)."""
    s = np.float32(2.0 ** pos)
    return (np.clip(np.rint(x * s), fixpos.QMIN, fixpos.QMAX) / s).astype(np.float32)


def refine(model: onnx.ModelProto, plan: qdq.QuantPlan, pos: qdq.Positions, method: str,
           rules: Mapping | None, feeds: Iterable[dict], cfg: RefineConfig = RefineConfig(),
           score: Callable[[qdq.Positions], float | None] | None = None,
           log: Callable[[str], None] | None = None,
           settled: frozenset[str] = frozenset()) -> tuple[qdq.Positions, dict]:
    """(refined positions, report section ``quantization.position_refinement``). Groups
    in ``settled`` (roots placed on a better objective, ``lsc.calib.exit_positions``) are
    left as they are."""
    t0 = time.perf_counter()
    if not 1 <= cfg.rounds <= MAX_ROUNDS:
        raise LscInputError(f"position refinement rounds must be in [1, {MAX_ROUNDS}], "
                            f"got {cfg.rounds}")
    feeds = list(feeds)[: cfg.samples]
    tapv = taps(model, plan.observed, feeds, cfg.threads)
    members = plan.groups.groups(plan.observed)
    order = {t: i for i, t in enumerate(plan.observed)}
    roots = sorted((r for r in members if r not in settled),
                   key=lambda r: min(order[t] for t in members[r]))
    wbase = qdq.base_weight_positions(plan, model, method)
    ctx = _Ctx(model, plan, tapv, cfg.threads)
    gpos = {r: pos.act[members[r][0]] for r in members}
    cur = qdq.positions_from_groups(plan, model, gpos, method, rules, wbase)
    changes, tried, blocked = [], 0, 0
    for rnd in range(cfg.rounds):
        moved = False
        for r in roots:
            block = ctx.block(r, members[r])
            if block is None:
                continue
            tried += rnd == 0
            base = ctx.error(block, cur)
            cands = [(d, candidate(plan, model, gpos, r, members[r], d, method, rules, wbase,
                                    cur)) for d in STEPS]
            blocked += sum(c is None for _, c in cands)
            best, best_err = _best(ctx, block, cands, base, cfg.min_gain)
            if best is not None:
                d, cur = best
                changes.append({"group": r, "members": len(members[r]), "from": gpos[r],
                                "to": gpos[r] + d, "block_error_before": base,
                                "block_error_after": best_err, "round": rnd + 1})
                gpos[r] += d
                moved = True
        if not moved:
            break
    before = float(sum(c["block_error_before"] for c in changes))
    after = float(sum(c["block_error_after"] for c in changes))
    section = {"rounds": cfg.rounds, "samples": len(feeds), "groups": len(roots),
               "tried": tried, "changed": len(changes), "blocked_candidates": blocked,
               "block_error_before": before, "block_error_after": after,
               "changes": changes}
    result = _guard(pos, cur, changes, score, section)
    section["seconds"] = round(time.perf_counter() - t0, 3)
    if log:
        log(f"quantization: position refinement changed {section['changed']} of {tried} "
            f"groups (their blocks' error {before:.4g} → {after:.4g})"
            + (" — reverted: the held-out output error rose" if section.get("reverted") else "")
            + f" in {section['seconds']:.1f} s")
    return result, section


def _best(ctx, block, cands, base, min_gain):
    """((step, assignment), score) of the allowed candidate with the lowest block score
    below ``base · (1 − min_gain)``, or (None, base); ties keep the earlier step."""
    best, best_err = None, base
    for d, cand in cands:
        if cand is None:
            continue
        e = ctx.error(block, cand)
        if e < best_err and e < base * (1.0 - min_gain):
            best, best_err = (d, cand), e
    return best, best_err


def _guard(pos, cur, changes, score, section) -> qdq.Positions:
    """``cur`` with the MinMSE assignment's adjustments (plus one line per change), or
    ``pos`` when ``score`` says the held-out output error rose."""
    refined = qdq.Positions(cur.act, cur.weight, cur.const, list(pos.adjustments) + [
        f"{c['group']}: position {c['from']} → {c['to']} (output-aware refinement)"
        for c in changes])
    if score is None or not changes:
        return refined if changes else pos
    e0, e1 = score(pos), score(refined)
    section["output_error_before"], section["output_error_after"] = e0, e1
    if e0 is not None and e1 is not None and e1 > e0:
        section["reverted"] = True
        return pos
    section["reverted"] = False
    return refined


def candidate(plan, model, gpos, root, members, d, method, rules, wbase, cur):
    """The full assignment with ``root`` moved by ``d``, or None when the rules do not allow
    it (they move it back, or they move another group)."""
    trial = dict(gpos)
    trial[root] += d
    try:
        cand = qdq.positions_from_groups(plan, model, trial, method, rules, wbase)
    except LscInputError:
        return None
    mine = set(members)
    if cand.act[members[0]] != trial[root]:
        return None
    if any(cand.act[t] != cur.act[t] for t in cur.act if t not in mine):
        return None
    return cand


def taps(model, names, feeds, threads) -> dict[str, np.ndarray]:
    """Float values of ``names`` on ``feeds``, stacked along a new leading axis."""
    sess = make_session(with_outputs(model, names), threads=threads)
    want = list(dict.fromkeys(names))
    per = [sess.run(want, f) for f in feeds]
    return {t: np.stack([p[i] for p in per]) for i, t in enumerate(want)}


class _Ctx:
    """The float model's structure around each group, its blocks (built once) and their
    scoring."""

    def __init__(self, model, plan, taps, threads=1):
        self.model, self.plan, self.taps = model, plan, taps
        g = model.graph
        self.inits = initializer_map(g)
        self.cons = consumers(g)
        self.by_name = {n.name: n for n in g.node}
        self.fused_act = {p: a for a, p in plan.fused.items()}
        self.convs = {c.node: c for c in plan.convs}
        self.consts = {(n, i): t for n, i, t in plan.consts}
        self.outputs = {o.name for o in g.output}
        self.qpoint = {n: self.by_name[a].output[0] for n, a in self.fused_act.items()}
        self.blocks: dict[str, _Block | None] = {}
        self.threads = threads

    def block(self, root, members) -> _Block | None:
        if root not in self.blocks:
            self.blocks[root] = self._build(members)
        return self.blocks[root]

    def _build(self, members) -> _Block | None:
        mine = set(members)
        nodes, seen, own = [], set(), []
        for t in members:
            readers = self.cons.get(t, [])
            if t in self.outputs or any(n.name not in self.plan.dpu_nodes for n in readers):
                own.append(t)
            for n in readers:
                if n.name in self.plan.dpu_nodes and not set(n.output) & mine \
                        and n.name not in self.plan.fused and n.name not in seen \
                        and self._scorable(n):
                    seen.add(n.name)
                    nodes.append(n)
        if not nodes:
            return _Block(None, [], [], [], [], [], own) if own else None
        return self._block_model(nodes, own)

    def _scorable(self, n: onnx.NodeProto) -> bool:
        """Whether the block can run ``n``: every input a tap, initializer or quantized
        operand, and its (fused) output a tap (Shape-like readers are not)."""
        out = self.qpoint.get(n.name, n.output[0] if n.output else "")
        return out in self.taps and all(
            not t or t in self.taps or t in self.inits for t in n.input)

    def _block_model(self, nodes, own) -> _Block:
        g_nodes, g_inputs, g_inits, names = [], [], [], set()
        acts, weights, biases, consts, outs = [], [], [], [], []

        def add_input(name):
            if name not in names:
                names.add(name)
                g_inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, None))

        for n in nodes:
            c = onnx.NodeProto()
            c.CopyFrom(n)
            spec = self.convs.get(n.name)
            for i, t in enumerate(n.input):
                if not t:
                    continue
                if spec is not None and i in (1, 2):
                    alias = f"__{'w' if i == 1 else 'b'}@{n.name}"
                    (weights if i == 1 else biases).append((alias, n.name))
                    c.input[i] = alias
                    add_input(alias)
                elif (n.name, i) in self.consts:
                    alias = f"__c{i}@{n.name}"
                    consts.append((alias, n.name, i))
                    c.input[i] = alias
                    add_input(alias)
                elif t in self.inits:
                    if t not in names:
                        names.add(t)
                        g_inits.append(self.inits[t])
                else:                    # a tap (``_scorable``)
                    if t not in acts:
                        acts.append(t)
                    add_input(t)
            g_nodes.append(c)
            act = self.fused_act.get(n.name)
            if act is not None:
                a = onnx.NodeProto()
                a.CopyFrom(self.by_name[act])
                for t in a.input[1:]:
                    if t and t in self.inits and t not in names:
                        names.add(t)
                        g_inits.append(self.inits[t])
                g_nodes.append(a)
            outs.append(self.qpoint.get(n.name, n.output[0]))
        fused = {self.by_name[a].name for a in self.fused_act.values()}
        for c in g_nodes:       # block-made values are private: other block nodes read taps
            if c.name in fused:
                c.input[0] += _PRIVATE
            for i, t in enumerate(c.output):
                c.output[i] = t + _PRIVATE
        g = helper.make_graph(g_nodes, "block", g_inputs,
                              [helper.make_tensor_value_info(o + _PRIVATE, TensorProto.FLOAT,
                                                             None) for o in outs], g_inits)
        m = helper.make_model(g, opset_imports=list(self.model.opset_import))
        m.ir_version = self.model.ir_version
        return _Block(make_session(m, threads=self.threads), acts, weights, biases, consts,
                      outs, own)

    def error(self, block: _Block, pos: qdq.Positions) -> float:
        """``Σ_outputs ‖y_q − y‖² / ‖y‖²`` of the block under ``pos`` (see the module doc)."""
        total = sum(rel_sq(fake_quant(self.taps[t], pos.act[t]), self.taps[t])
                    for t in block.own)
        if block.session is None:
            return float(total)
        feed = self._operands(block, pos)
        n = next(iter(self.taps.values())).shape[0]
        names = [o + _PRIVATE for o in block.outputs]
        got = [block.session.run(names, {k: (v[i] if k in block.act_inputs else v)
                                                 for k, v in feed.items()}) for i in range(n)]
        for j, o in enumerate(block.outputs):
            y = np.stack([g[j] for g in got])
            total += rel_sq(fake_quant(y, pos.act[o]), self.taps[o])
        return float(total)

    def _operands(self, block: _Block, pos: qdq.Positions) -> dict[str, np.ndarray]:
        feed = {t: fake_quant(self.taps[t], pos.act[t]) for t in block.act_inputs}
        for alias, node in block.weights:
            w = numpy_helper.to_array(self.inits[self.convs[node].weight])
            wp = pos.weight[node]
            feed[alias] = (fixpos.quantize_weight(w, wp).astype(np.float32)
                           * np.float32(2.0 ** -wp))
        for alias, node in block.biases:
            b = numpy_helper.to_array(self.inits[self.convs[node].bias])
            bp = pos.weight[node] + pos.act[self.convs[node].input]
            feed[alias] = (fixpos.quantize_bias(b, bp)[0].astype(np.float64)
                           * 2.0 ** -bp).astype(np.float32)
        for alias, node, i in block.consts:
            v = numpy_helper.to_array(self.inits[self.consts[(node, i)]])
            p = pos.const[(node, i)]
            feed[alias] = fixpos.quantize_weight(v, p).astype(np.float32) * np.float32(2.0 ** -p)
        return feed


def rel_sq(q: np.ndarray, ref: np.ndarray) -> float:
    d = (q.astype(np.float64) - ref.astype(np.float64)).ravel()
    e = float(np.square(ref.astype(np.float64)).sum())
    return float(np.square(d).sum()) / e if e > 0 else float(np.square(d).sum())
