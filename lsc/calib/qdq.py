"""Where quantization goes (``plan``) and the QDQ model itself (``build``).

Follows docs/quantized-model-contract.md. Inside the DPU node set:

- fused activations (no Q/DQ between them and their producer): Conv/ConvTranspose/Gemm
  followed by Relu, Clip(0, 6), LeakyRelu(26/256), HardSwish or HardSigmoid; Add followed by
  Relu; the producer's output must feed only that activation and not be a graph output;
- every other DPU op output of float type is a quantization point (Q → DQ);
- every float tensor a DPU node reads that comes from outside the DPU set (graph input or a
  CPU node) gets Q → DQ on entry, read by the DPU consumers only;
- weights (Conv/ConvTranspose/Gemm input 1, MatMul/Add/Mul/Concat constant operands) become
  int8 initializers with their own position; biases int32 at ``wpos + ipos``;
- position sharing: Concat inputs and output form one group; pass-through ops (MaxPool,
  nearest Resize, Reshape, Flatten, Transpose, Slice, Squeeze, Unsqueeze, Split, Pad,
  Identity) put their output in their input's group.

Names: a quantization point X keeps its float name; Q writes ``X_q``-style names, DQ
``X_dq``-style ones and every consumer is re-pointed at the DQ. A graph output X is the
DQ's output; its producer then writes ``X_fp``. ``plan.qname`` maps float names to the
names the (float, pre-Q) tensors carry in the quantized model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from lsc.backends.base import ANY_TENSOR, ActPositionRule
from lsc.calib import fixpos
from lsc.errors import LscInputError
from lsc.ir.graph import NameGen, attr, consumers, initializer_map, producers
from lsc.ir.ops import ACTIVATION_OPS

METADATA_KEY = "lsc.quantization"
WEIGHTED = ("Conv", "ConvTranspose", "Gemm")
FUSABLE_ACTS = ACTIVATION_OPS        # the activations a DPU op fuses (lsc.ir.ops, one list)
PASS_THROUGH = ("MaxPool", "Reshape", "Flatten", "Transpose", "Slice", "Squeeze", "Unsqueeze",
                "Split", "Pad", "Identity")
CONST_OPERAND_OPS = ("Add", "Mul", "Sub", "MatMul", "Concat")
_NON_FLOAT_OPS = ("Shape", "Size", "NonZero", "ArgMax", "ArgMin")
LEAKY_ALPHA = 26 / 256


@dataclass
class ConvSpec:
    node: str
    op_type: str
    input: str          # float name of the activation input
    output: str         # float name of the conv's own output (pre-activation)
    qpoint: str         # float name where its Q/DQ sits (after a fused activation)
    weight: str
    bias: str | None
    act: str | None = None      # fused activation op type (None: linear)
    act_alpha: float = 0.0      # LeakyRelu slope / HardSigmoid alpha
    act_beta: float = 0.0       # HardSigmoid beta


@dataclass
class QuantPlan:
    dpu_nodes: set[str]
    qpoints: list[str]                 # DPU op outputs that get Q/DQ, graph order
    boundary_inputs: list[str]         # tensors entering the DPU set
    convs: list[ConvSpec]
    adds: list[tuple[str, list[str], str]]   # (node, activation inputs, output qpoint)
    consts: list[tuple[str, int, str]]       # (node, input index, initializer) non-conv consts
    groups: fixpos.UnionFind
    fused: dict[str, str] = field(default_factory=dict)   # activation node → producer node

    @property
    def observed(self) -> list[str]:
        return list(self.boundary_inputs) + list(self.qpoints)

    def score_layers(self) -> list[str]:
        """AVIS 'layers': the fused output (Q point) of every DPU Conv/ConvTranspose."""
        seen, out = set(), []
        for c in self.convs:
            if c.op_type != "Gemm" and c.qpoint not in seen:
                seen.add(c.qpoint)
                out.append(c.qpoint)
        return out


def _float_tensor(name, dtypes) -> bool:
    t = dtypes.get(name)
    return t is None or t in (TensorProto.FLOAT, TensorProto.FLOAT16, TensorProto.DOUBLE)


def _is_fusable(act: onnx.NodeProto, producer: onnx.NodeProto, inits) -> bool:
    if act.op_type not in FUSABLE_ACTS:
        return False
    if producer.op_type == "Add":
        return act.op_type == "Relu"
    if producer.op_type not in WEIGHTED:
        return False
    if act.op_type == "LeakyRelu":
        return abs(attr(act, "alpha", 0.01) - LEAKY_ALPHA) < 1e-9
    if act.op_type == "Clip":
        lo = _const(act, 1, inits)
        hi = _const(act, 2, inits)
        return lo is not None and hi is not None and float(lo) == 0.0 and float(hi) == 6.0
    return True


def _const(node, idx, inits):
    if len(node.input) <= idx or node.input[idx] not in inits:
        return None
    return numpy_helper.to_array(inits[node.input[idx]])


def plan(model: onnx.ModelProto, dpu_nodes: set[str]) -> QuantPlan:
    """Decide every quantization point, weight and shared-position group (see module doc)."""
    g = model.graph
    names = [n.name for n in g.node]
    missing = set(dpu_nodes) - set(names)
    if missing:
        raise LscInputError(f"DPU node set names unknown nodes: {sorted(missing)[:5]}")
    if len(set(names)) != len(names) or "" in names:
        raise LscInputError("quantization needs unique, non-empty node names")
    inits = initializer_map(g)
    prod = producers(g)
    cons = consumers(g)
    outputs = {o.name for o in g.output}
    graph_inputs = {i.name for i in g.input} - set(inits)
    from lsc.ir.graph import value_dtypes
    dtypes = value_dtypes(model)

    fused: dict[str, str] = {}
    for n in g.node:
        if n.name not in dpu_nodes or not n.input or n.input[0] not in prod:
            continue
        p = prod[n.input[0]]
        if (p.name in dpu_nodes and _is_fusable(n, p, inits) and len(cons[p.output[0]]) == 1
                and p.output[0] not in outputs):
            fused[n.name] = p.name
    fused_into = {v: k for k, v in fused.items()}
    by_name = {n.name: n for n in g.node}

    qpoints, boundary, convs, adds, consts = [], [], [], [], []
    seen_boundary = set()
    groups = fixpos.UnionFind()
    for n in g.node:
        if n.name not in dpu_nodes:
            continue
        for idx, t in enumerate(n.input):
            if not t or t in inits or not _float_tensor(t, dtypes):
                continue
            if t in prod and prod[t].op_type == "Constant":
                continue
            if n.name in fused and idx == 0:
                continue
            p = prod.get(t)
            if (p is None or p.name not in dpu_nodes) and t not in seen_boundary:
                if t in graph_inputs or p is not None:
                    seen_boundary.add(t)
                    boundary.append(t)
        if n.op_type in _NON_FLOAT_OPS:
            continue
        if n.name in fused_into:
            continue   # its Q/DQ goes after the fused activation
        outs = [o for o in n.output if o and _float_tensor(o, dtypes)]
        qpoints.extend(outs)
        producer = by_name[fused[n.name]] if n.name in fused else n
        if producer.op_type in WEIGHTED and len(producer.input) > 1 \
                and producer.input[1] in inits:
            spec = ConvSpec(producer.name, producer.op_type, producer.input[0],
                            producer.output[0], outs[0], producer.input[1],
                            producer.input[2] if len(producer.input) > 2
                            and producer.input[2] else None)
            if n.name in fused:
                spec.act = n.op_type
                if n.op_type == "LeakyRelu":
                    spec.act_alpha = float(attr(n, "alpha", 0.01))
                elif n.op_type == "HardSigmoid":
                    spec.act_alpha = float(attr(n, "alpha", 0.2))
                    spec.act_beta = float(attr(n, "beta", 0.5))
            convs.append(spec)
        if producer.op_type == "Add":
            acts = [t for t in producer.input if t not in inits]
            adds.append((producer.name, acts, outs[0]))
        if producer.op_type in CONST_OPERAND_OPS:
            for idx, t in enumerate(producer.input):
                if t in inits and _float_tensor(t, dtypes):
                    consts.append((producer.name, idx, t))
        if n.op_type == "Concat":
            for t in n.input:
                if t not in inits:
                    groups.union(t, outs[0])
        elif n.op_type in PASS_THROUGH or (
                n.op_type == "Resize" and attr(n, "mode", b"nearest") in (b"nearest", "nearest")):
            for o in outs:
                groups.union(n.input[0], o)
    for t in boundary + qpoints:
        groups.find(t)
    return QuantPlan(set(dpu_nodes), qpoints, boundary, convs, adds, consts, groups, fused)


@dataclass
class Positions:
    act: dict[str, int]                 # float tensor name → position
    weight: dict[str, int]              # conv node → weight position
    const: dict[tuple[str, int], int]   # (node, input idx) → position
    adjustments: list[str] = field(default_factory=list)


def resolve_positions(plan: QuantPlan, model: onnx.ModelProto, hists: dict,
                      method: str, rules: Mapping[str, ActPositionRule] | None = None
                      ) -> Positions:
    """Group positions from merged histograms, then the DPU shift constraints and the
    backend's activation rules ``rules`` (``QuantScheme.act_rules``; see docs)."""
    groups = plan.groups.groups(plan.observed)
    gpos: dict[str, int] = {}
    for root, members in groups.items():
        h = hists[members[0]]
        for m in members[1:]:
            h = h.merged(hists[m])
        gpos[root] = fixpos.activation_pos(h, method)
    return positions_from_groups(plan, model, gpos, method, rules)


def act_outputs(plan: QuantPlan, model: onnx.ModelProto
                ) -> list[tuple[str, str, str | None, str | None]]:
    """(activation op type, its quantized output, the fused conv node or None, the input of a
    standalone one or None) for every DPU activation: the fused ones (after a Conv /
    ConvTranspose / Gemm) and the standalone ones."""
    out = [(c.act, c.qpoint, c.node, None) for c in plan.convs if c.act]
    for n in model.graph.node:
        if n.name in plan.dpu_nodes and n.op_type in FUSABLE_ACTS and n.name not in plan.fused \
                and n.output[0] in plan.groups.parent:
            out.append((n.op_type, n.output[0], None,
                        n.input[0] if n.input[0] in plan.groups.parent else None))
    return out


def products(plan: QuantPlan, model: onnx.ModelProto) -> list[tuple[str, str, str, str]]:
    """(node, input a, input b, output) for every DPU Mul of two quantized tensors."""
    observed = plan.groups.parent
    return [(n.name, n.input[0], n.input[1], n.output[0]) for n in model.graph.node
            if n.op_type == "Mul" and n.name in plan.dpu_nodes and len(n.input) == 2
            and all(t in observed for t in (n.input[0], n.input[1], n.output[0]))]


def _product_outputs(plan, model, rules, gpos, adjustments) -> None:
    """A two-tensor Mul's output position moved (in place) until its output shift
    ``apos + bpos − opos`` lies in the rule's ``product_shift`` range."""
    r = rules.get("Mul")
    if r is None or r.product_shift == _NO_BOUND:
        return
    find = plan.groups.find
    lo, hi = r.product_shift
    for node, a, b, out in products(plan, model):
        root, s = find(out), gpos[find(a)] + gpos[find(b)]
        new = _clamp(gpos[root], (None if hi is None else s - hi, None if lo is None else s - lo))
        if new != gpos[root]:
            adjustments.append(f"{root}: position {gpos[root]} → {new} ({node}: product "
                               f"shift in [{lo}, {hi}])")
            gpos[root] = new


def _group_bounds(plan, model, rules) -> dict[str, tuple[int | None, int | None]]:
    """Per position group, the intersection of the ``out`` bounds of the activations in it."""
    bounds: dict[str, tuple[int | None, int | None]] = {}

    def meet(t, rlo, rhi):
        root = plan.groups.find(t)
        lo, hi = bounds.get(root, (None, None))
        lo = rlo if lo is None else (lo if rlo is None else max(lo, rlo))
        hi = rhi if hi is None else (hi if rhi is None else min(hi, rhi))
        bounds[root] = (lo, hi)

    every = rules.get(ANY_TENSOR)
    if every is not None and every.out != _NO_BOUND:
        for t in plan.observed:
            meet(t, *every.out)
    for op, t, _, inp in act_outputs(plan, model):
        r = rules.get(op)
        if r is None:
            continue
        if r.out != _NO_BOUND:
            meet(t, *r.out)
        if inp is not None and r.inp != _NO_BOUND:
            meet(inp, *r.inp)
    return {k: v for k, v in bounds.items() if v != _NO_BOUND}


def _standalone_inputs(plan, model, rules, gpos, bounds, adjustments) -> None:
    """A standalone activation's input no coarser than ``in_shift_max`` below its output (the
    input is made finer and keeps that as its group's lower bound), in place."""
    find = plan.groups.find
    for op, t, _, inp in act_outputs(plan, model):
        r = rules.get(op)
        if inp is None or r is None or r.in_shift_max is None:
            continue
        need, root = gpos[find(t)] - r.in_shift_max, find(inp)
        lo, hi = bounds.get(root, _NO_BOUND)
        bounds[root] = (need if lo is None else max(lo, need), hi)
        if gpos[root] < need:
            adjustments.append(f"{root}: position {gpos[root]} → {need} ({op} input at most "
                               f"{r.in_shift_max} coarser than its output)")
            gpos[root] = need


def _clamp(v: int, lo_hi: tuple[int | None, int | None]) -> int:
    lo, hi = lo_hi
    if lo is not None and v < lo:
        v = lo
    if hi is not None and v > hi:
        v = hi
    return v


_NO_BOUND = (None, None)


def _align_adds(plan: QuantPlan, gpos: dict[str, int], bounds: dict, adjustments: list[str]
                ) -> None:
    """Eltwise Add read shifts ``ipos − opos`` in [0, 7], in place, to a fixed point (at most
    64 rounds): the output moves to its coarsest input, but no coarser than its group's lower
    bound — then the inputs below it are made finer and inherit that bound (so an upstream
    Add cannot coarsen them again); an input more than 7 finer than the output is coarsened,
    but not below its own bound — then the output is made finer instead."""
    find = plan.groups.find
    read_max = fixpos.ELTWISE_READ_RANGE[1]

    def lower(root):
        return bounds.get(root, _NO_BOUND)[0]

    def raise_bound(root, lo):
        old_lo, hi = bounds.get(root, _NO_BOUND)
        bounds[root] = (lo if old_lo is None else max(old_lo, lo), hi)

    def move(root, new, what, why):
        adjustments.append(f"{what} position {gpos[root]} → {new} ({why})")
        gpos[root] = new

    for _ in range(64):
        changed = False
        for node, ins, out in plan.adds:
            ro = find(out)
            lo = min(gpos[find(t)] for t in ins) if ins else gpos[ro]
            if gpos[ro] > lo:
                new = _clamp(lo, (lower(ro), None))
                if new != gpos[ro]:
                    move(ro, new, f"{node}: output", "read shift ≥ 0")
                    changed = True
                for t in ins:
                    rt = find(t)
                    if gpos[rt] < new:
                        raise_bound(rt, new)
                        move(rt, new, f"{node}: input {t}", f"read shift ≥ 0, output bound {new}")
                        changed = True
            for t in ins:
                rt = find(t)
                if gpos[rt] - gpos[ro] > read_max:
                    new = _clamp(gpos[ro] + read_max, (lower(rt), None))
                    if new != gpos[rt]:
                        move(rt, new, f"{node}: input {t}", "read shift ≤ 7")
                    if new - gpos[ro] > read_max:
                        raise_bound(ro, new - read_max)
                        move(ro, new - read_max, f"{node}: output",
                             f"read shift ≤ 7, input bound {new}")
                    changed = True
        if not changed:
            break


def _conv_weight_pos(c: ConvSpec, wp: int, act: dict[str, int], rules, adjustments) -> int:
    """The conv's weight position: ``shift_cut = wpos + ipos − opos`` in [0, 16], then the
    accumulator ``wpos + ipos`` inside its fused activation's ``acc`` bounds."""
    ipos, opos = act[c.input], act[c.qpoint]
    adj = fixpos.conv_weight_pos_for_shift(wp, ipos, opos)
    if adj != wp:
        adjustments.append(f"{c.node}: weight position {wp} → {adj} (shift_cut in [0, 16])")
    r = rules.get(c.act) if c.act else None
    if r is not None and r.acc != _NO_BOUND:
        acc = _clamp(adj + ipos, r.acc)
        if acc != adj + ipos:
            adjustments.append(f"{c.node}: weight position {adj} → {acc - ipos} ({c.act} "
                               f"accumulator position {adj + ipos} → {acc})")
            adj = acc - ipos
    return adj


def base_weight_positions(plan: QuantPlan, model: onnx.ModelProto, method: str) -> dict[str, int]:
    """Conv node → its weight position from the weights alone (before the shift rules)."""
    inits = initializer_map(model.graph)
    return {c.node: fixpos.weight_pos(numpy_helper.to_array(inits[c.weight]), method)
            for c in plan.convs}


def positions_from_groups(plan: QuantPlan, model: onnx.ModelProto, gpos: dict[str, int],
                          method: str, rules: Mapping[str, ActPositionRule] | None = None,
                          weight_pos: dict[str, int] | None = None) -> Positions:
    """Every position from the group positions ``gpos`` (root → position; not modified):
    the activation rules' output bounds, the eltwise alignment, the conv weights (MinMSE, or
    ``weight_pos`` node → position when given, then the shift and accumulator rules) and the
    constant operands. LscInputError when the result still breaks a rule (``violations``)."""
    rules = rules or {}
    inits = initializer_map(model.graph)
    gpos = dict(gpos)
    adjustments: list[str] = []
    bounds = _group_bounds(plan, model, rules)
    for root, b in sorted(bounds.items()):
        new = _clamp(gpos[root], b)
        if new != gpos[root]:
            adjustments.append(f"{root}: position {gpos[root]} → {new} (activation rule: "
                               f"position in [{b[0]}, {b[1]}])")
            gpos[root] = new
    _standalone_inputs(plan, model, rules, gpos, bounds, adjustments)
    _align_adds(plan, gpos, bounds, adjustments)
    _product_outputs(plan, model, rules, gpos, adjustments)
    find = plan.groups.find
    act = {t: gpos[find(t)] for t in plan.observed}
    weight = {}
    for c in plan.convs:
        wp = (weight_pos[c.node] if weight_pos is not None else
              fixpos.weight_pos(numpy_helper.to_array(inits[c.weight]), method))
        weight[c.node] = _conv_weight_pos(c, wp, act, rules, adjustments)
    const = {}
    add_out = {node: out for node, _, out in plan.adds}
    concat_out = {}
    for n in model.graph.node:
        if n.op_type == "Concat" and n.name in plan.dpu_nodes:
            concat_out[n.name] = n.output[0]
    for node, idx, t in plan.consts:
        v = numpy_helper.to_array(inits[t])
        if node in concat_out:
            p = act[concat_out[node]]
        else:
            p = fixpos.weight_pos(v, method)
            if node in add_out:
                o = act[add_out[node]]
                p = min(max(p, o), o + fixpos.ELTWISE_READ_RANGE[1])
        const[(node, idx)] = p
    pos = Positions(act, weight, const, adjustments)
    bad = violations(plan, model, pos, rules)
    if bad:
        raise LscInputError(f"fix positions: no assignment satisfies the backend's shift "
                            f"and activation rules ({bad[0]}; {len(bad)} in all)")
    return pos


def violations(plan: QuantPlan, model: onnx.ModelProto, pos: Positions,
               rules: Mapping[str, ActPositionRule] | None = None) -> list[str]:
    """Every rule ``pos`` breaks: eltwise Add read shifts in [0, 7], conv shift_cut in
    [0, 16] and the activation rules (output bounds; a fused activation's accumulator)."""
    rules = rules or {}
    bad = []
    for node, ins, out in plan.adds:
        for t in ins:
            d = pos.act[t] - pos.act[out]
            if not fixpos.ELTWISE_READ_RANGE[0] <= d <= fixpos.ELTWISE_READ_RANGE[1]:
                bad.append(f"{node}: read shift {d} of {t}")
    convs = {c.node: c for c in plan.convs}
    for c in plan.convs:
        cut = pos.weight[c.node] + pos.act[c.input] - pos.act[c.qpoint]
        if not fixpos.SHIFT_CUT_RANGE[0] <= cut <= fixpos.SHIFT_CUT_RANGE[1]:
            bad.append(f"{c.node}: shift_cut {cut}")
    for op, t, conv, inp in act_outputs(plan, model):
        r = rules.get(op)
        if r is None:
            continue
        acc = None if conv is None else pos.weight[conv] + pos.act[convs[conv].input]
        if not r.admits(pos.act[t], acc):
            bad.append(f"{op} output {t}: position {pos.act[t]}"
                       + ("" if acc is None else f", accumulator {acc}"))
        if inp is not None and (_clamp(pos.act[inp], r.inp) != pos.act[inp] or (
                r.in_shift_max is not None and pos.act[t] - pos.act[inp] > r.in_shift_max)):
            bad.append(f"{op} input {inp}: position {pos.act[inp]}, output {pos.act[t]}")
    every = rules.get(ANY_TENSOR)
    for t in plan.observed if every is not None else ():
        if _clamp(pos.act[t], every.out) != pos.act[t]:
            bad.append(f"{t}: position {pos.act[t]} outside [{every.out[0]}, {every.out[1]}]")
    r = rules.get("Mul")
    lo_hi = _NO_BOUND if r is None else r.product_shift
    for node, a, b, out in products(plan, model):
        s = pos.act[a] + pos.act[b] - pos.act[out]
        if _clamp(s, lo_hi) != s:
            bad.append(f"{node}: product shift {s} outside [{lo_hi[0]}, {lo_hi[1]}]")
    return bad


def _scalar(name, value, dtype):
    return numpy_helper.from_array(np.array(value, dtype=dtype), name)


def build(model: onnx.ModelProto, plan: QuantPlan, pos: Positions,
          bias_delta: dict[str, np.ndarray] | None = None) -> tuple[onnx.ModelProto, dict]:
    """The QDQ model. ``bias_delta`` (conv node → per-channel float) is added to the bias
    before it is quantized (bias correction). Returns (model, info) where info holds the
    metadata positions, the name map and bias saturation counts."""
    bias_delta = bias_delta or {}
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    inits = initializer_map(g)
    names = NameGen(g)
    outputs = {o.name for o in g.output}
    scales: dict[int, str] = {}
    new_inits: list[onnx.TensorProto] = []
    zp8 = names("lsc_zp_int8")
    zp32 = names("lsc_zp_int32")
    new_inits += [_scalar(zp8, 0, np.int8), _scalar(zp32, 0, np.int32)]

    def scale(p: int) -> str:
        if p not in scales:
            scales[p] = names(f"lsc_scale_2pow{-p}".replace("-", "m"))
            new_inits.append(_scalar(scales[p], np.float32(2.0 ** -p), np.float32))
        return scales[p]

    qname: dict[str, str] = {}
    meta: dict[str, int] = {}
    saturated: dict[str, int] = {}
    bpos_of: dict[str, int] = {}
    before: dict[str, list[onnx.NodeProto]] = {}   # node name → nodes inserted before it
    after: dict[str, list[onnx.NodeProto]] = {}
    dq_of: dict[str, str] = {}
    prologue: list[onnx.NodeProto] = []

    def qdq(src: str, p: int, out: str | None = None) -> tuple[list, str]:
        q = names(f"{src}_q")
        dq = out or names(f"{src}_dq")
        return [helper.make_node("QuantizeLinear", [src, scale(p), zp8], [q], name=names(f"{src}_Q")),
                helper.make_node("DequantizeLinear", [q, scale(p), zp8], [dq],
                                 name=names(f"{src}_DQ"))], dq

    prod = producers(g)
    for t in plan.boundary_inputs:
        p = pos.act[t]
        nodes, dq = qdq(t, p)
        dq_of[t] = dq
        meta[t] = p
        if t in prod:
            after.setdefault(prod[t].name, []).extend(nodes)
        else:
            prologue.extend(nodes)
    renamed_outputs: dict[str, str] = {}
    for t in plan.qpoints:
        p = pos.act[t]
        meta[t] = p
        node = prod[t]
        if t in outputs:
            fp = names(f"{t}_fp")
            renamed_outputs[t] = fp
            for i, o in enumerate(node.output):
                if o == t:
                    node.output[i] = fp
            nodes, _ = qdq(fp, p, out=t)
            qname[t] = fp
            dq_of[t] = t
        else:
            nodes, dq = qdq(t, p)
            dq_of[t] = dq
        after.setdefault(node.name, []).extend(nodes)
    # conv outputs renamed because they were graph outputs
    for c in plan.convs:
        qname.setdefault(c.output, renamed_outputs.get(c.output, c.output))

    # re-point consumers at the DQ outputs
    qpoint_set = set(plan.qpoints)
    boundary_set = set(plan.boundary_inputs)
    for n in g.node:
        for i, t in enumerate(n.input):
            if t in qpoint_set and t not in outputs:
                n.input[i] = dq_of[t]
            elif t in boundary_set and n.name in plan.dpu_nodes:
                n.input[i] = dq_of[t]

    # weights, biases, constants
    by_name = {n.name: n for n in g.node}
    use_count: dict[str, int] = {}
    for c in plan.convs:
        use_count[c.weight] = use_count.get(c.weight, 0) + 1
    for c in plan.convs:
        node = by_name[c.node]
        w = numpy_helper.to_array(inits[c.weight])
        wp = pos.weight[c.node]
        wq = names(f"{c.weight}_int8")
        new_inits.append(numpy_helper.from_array(fixpos.quantize_weight(w, wp), wq))
        wdq = names(f"{c.weight}_dq")
        before.setdefault(c.node, []).append(
            helper.make_node("DequantizeLinear", [wq, scale(wp), zp8], [wdq], name=names(f"{c.weight}_DQ")))
        node.input[1] = wdq
        meta[c.weight if use_count[c.weight] == 1 else f"{c.weight}@{c.node}"] = wp
        ipos = pos.act[c.input]
        bpos = wp + ipos
        oc = w.shape[1] * (attr(node, "group", 1) or 1) if c.op_type == "ConvTranspose" else (
            w.shape[0] if c.op_type == "Conv" else _gemm_out(node, w))
        b = (numpy_helper.to_array(inits[c.bias]).astype(np.float64) if c.bias
             else np.zeros(oc, np.float64))
        if c.node in bias_delta:
            b = b + bias_delta[c.node]
        bpos_of[c.node] = bpos
        if c.bias is None and c.node not in bias_delta:
            continue
        bq_vals, sat = fixpos.quantize_bias(b, bpos)
        if sat:
            saturated[c.node] = sat
        base = c.bias or f"{c.node}_bias"
        bq = names(f"{base}_int32")
        new_inits.append(numpy_helper.from_array(bq_vals, bq))
        bdq = names(f"{base}_dq")
        before[c.node].append(helper.make_node("DequantizeLinear", [bq, scale(bpos), zp32], [bdq],
                                               name=names(f"{base}_DQ")))
        while len(node.input) < 3:
            node.input.append("")
        node.input[2] = bdq
        meta[(c.bias if use_count[c.weight] == 1 else f"{c.bias}@{c.node}") if c.bias
             else f"{c.node}_bias"] = bpos
    for node_name, idx, t in plan.consts:
        node = by_name[node_name]
        v = numpy_helper.to_array(inits[t])
        p = pos.const[(node_name, idx)]
        cq = names(f"{t}_int8")
        new_inits.append(numpy_helper.from_array(fixpos.quantize_weight(v, p), cq))
        cdq = names(f"{t}_dq")
        before.setdefault(node_name, []).append(
            helper.make_node("DequantizeLinear", [cq, scale(p), zp8], [cdq], name=names(f"{t}_DQ")))
        node.input[idx] = cdq
        meta[f"{t}@{node_name}"] = p

    ordered = list(prologue)
    for n in g.node:
        ordered.extend(before.get(n.name, []))
        ordered.append(n)
        ordered.extend(after.get(n.name, []))
    del g.node[:]
    g.node.extend(ordered)
    g.initializer.extend(new_inits)
    # value_info of renamed tensors would be stale: drop value_info for them
    keep = [vi for vi in g.value_info if vi.name not in renamed_outputs]
    del g.value_info[:]
    g.value_info.extend(keep)
    from lsc.ir.graph import remove_unused_initializers
    remove_unused_initializers(g)
    fix_meta = {"version": 1, "fix_pos": dict(sorted(meta.items()))}
    del m.metadata_props[:]
    for p in model.metadata_props:
        if p.key != METADATA_KEY:
            m.metadata_props.append(p)
    m.metadata_props.append(onnx.StringStringEntryProto(key=METADATA_KEY,
                                                        value=json.dumps(fix_meta, sort_keys=True)))
    return m, {"fix_pos": fix_meta["fix_pos"], "qname": qname, "bias_saturated": saturated,
               "bpos": bpos_of}


def _gemm_out(node, w):
    return w.shape[0] if attr(node, "transB", 0) else w.shape[1]
