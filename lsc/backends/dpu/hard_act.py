"""The DPU's hard-swish / hard-sigmoid and global average pool spelled with stock ONNX ops,
and their matchers (so ONNX Runtime computes the DPU's own arithmetic, bit for bit).

The DPU computes (docs/isa.md, act 4 / 5; ``o`` the output position, ``g`` the guard bits,
``v`` the exact value in front of the activation, e.g. a conv's accumulator plus bias):

    t = R(v · 2^(o+g))                      R = DPU_ROUND, floor(x + 1/2)
    h = clip(t + 3·2^(o+g), 0, 6·2^(o+g))
    hard-swish:   y = R(t · h · 2731 · 2^-(14 + o + 2g))
    hard-sigmoid: y = R(h · 2731 · 2^-(14 + g))
    out = sat(y)                             (int8 at position o)

A quantizer that wants ONNX Runtime to compute exactly this (so the reference agrees with the
hardware bit for bit instead of within 1 LSB per layer) writes, between the op and the
output's QuantizeLinear, the chain ``spell`` builds:

    Mul(2^(o+g)) → Add(1/2) → Floor → Cast(double) → Add(3·2^(o+g)) → Clip(0, 6·2^(o+g))
    → [Mul(t, h)] → Mul(2731·2^-k) → Add(1/2) → Floor → Mul(2^-o) → Cast(float) → Q(2^-o)

(k = 14 + o + 2g for hard-swish, 14 + g for hard-sigmoid). Every step is exact: ``v · 2^(o+g)``
is a power-of-two scaling of an exact float32 value (|·| < 2^22 keeps ``+ 1/2`` exact),
``floor(x + 1/2)`` is DPU_ROUND, the rest runs in float64 where t·h·2731 < 2^53, and the final
value is an integer times 2^-o, which QuantizeLinear maps to itself (saturating). ``match``
recognises the chain in quantized.onnx so the lowering fuses it as act 4 / 5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

HS_MULT = 2731


@dataclass
class Spelled:
    kind: str                 # "hardswish" | "hardsigmoid"
    o: int
    g: int
    source: str               # the float tensor the chain reads (the op's output)
    nodes: list[onnx.NodeProto]


def _k(kind: str, o: int, g: int) -> int:
    return 14 + o + 2 * g if kind == "hardswish" else 14 + g


def spell(source: str, kind: str, o: int, g: int, prefix: str) -> tuple[list[onnx.NodeProto],
                                                                      list[onnx.TensorProto], str]:
    """Nodes and initializers computing the DPU's ``kind`` on float ``source``; → (nodes, inits,
    float output name to feed the QuantizeLinear at 2^-o)."""
    nodes, inits = [], []

    def c(name, val, dt):
        inits.append(numpy_helper.from_array(np.array(val, dt), f"{prefix}_{name}"))
        return f"{prefix}_{name}"

    def n(op, ins, name, **kw):
        nodes.append(helper.make_node(op, ins, [f"{prefix}_{name}"], name=f"{prefix}_{name}", **kw))
        return f"{prefix}_{name}"

    s = 2.0 ** (o + g)
    x = n("Mul", [source, c("s", s, np.float32)], "x")
    t = n("Floor", [n("Add", [x, c("half", 0.5, np.float32)], "xh")], "t")
    td = n("Cast", [t], "td", to=TensorProto.DOUBLE)
    h = n("Clip", [n("Add", [td, c("three", 3 * s, np.float64)], "t3"), c("lo", 0.0, np.float64),
                   c("hi", 6 * s, np.float64)], "h")
    p = n("Mul", [td, h], "th") if kind == "hardswish" else h
    z = n("Mul", [p, c("m", HS_MULT * 2.0 ** -_k(kind, o, g), np.float64)], "z")
    y = n("Floor", [n("Add", [z, c("half_d", 0.5, np.float64)], "zh")], "y")
    yo = n("Mul", [y, c("so", 2.0 ** -o, np.float64)], "yo")
    return nodes, inits, n("Cast", [yo], "out", to=TensorProto.FLOAT)


def _walker(prod: dict, const, chain: list):
    """``step(tensor, op)``: the producer of ``tensor`` if it is an ``op`` (appended to
    ``chain``); ``cval(node, idx)``: that input's scalar constant. Both raise LookupError on
    a mismatch, which the matchers turn into "no match"."""

    def step(tensor, op):
        node = prod.get(tensor)
        if node is None or node.op_type != op:
            raise LookupError
        chain.append(node)
        return node

    def cval(node, idx):
        v = const(node.input[idx]) if len(node.input) > idx and node.input[idx] else None
        if v is None or v.size != 1:
            raise LookupError
        return float(v.reshape(()))

    return step, cval


def match(name: str, prod: dict, const) -> Spelled | None:
    """The spelled chain ending in float tensor ``name`` (what a QuantizeLinear reads), or None.
    ``prod``: tensor → producing node; ``const(name)``: constant value or None."""
    chain: list[onnx.NodeProto] = []

    step, cval = _walker(prod, const, chain)

    try:
        out = step(name, "Cast")
        yo = step(out.input[0], "Mul")
        so = cval(yo, 1)
        y = step(yo.input[0], "Floor")
        zh = step(y.input[0], "Add")
        if cval(zh, 1) != 0.5:
            return None
        z = step(zh.input[0], "Mul")
        m = cval(z, 1)
        inner = prod.get(z.input[0])
        kind = "hardswish" if inner is not None and inner.op_type == "Mul" else "hardsigmoid"
        if kind == "hardswish":
            th = step(z.input[0], "Mul")
            h = step(th.input[1], "Clip")
        else:
            h = step(z.input[0], "Clip")
        t3 = step(h.input[0], "Add")
        s = cval(t3, 1) / 3
        td = step(t3.input[0], "Cast")
        if kind == "hardswish" and th.input[0] != td.output[0]:
            return None
        t = step(td.input[0], "Floor")
        xh = step(t.input[0], "Add")
        x = step(xh.input[0], "Mul")
        if cval(xh, 1) != 0.5 or cval(x, 1) != s or cval(h, 1) != 0.0 or cval(h, 2) != 6 * s:
            return None
    except LookupError:
        return None
    if not (so > 0 and s > 0):
        return None
    o = -int(round(np.log2(so)))
    g = int(round(np.log2(s))) - o
    if 2.0 ** -o != so or 2.0 ** (o + g) != s or g < 0 or m != HS_MULT * 2.0 ** -_k(kind, o, g):
        return None
    return Spelled(kind, o, g, x.input[0], chain[::-1])


# ----------------------------------------------------------------------------- global average pool

@dataclass
class SpelledPool:
    factor: float             # mult · 2^(ipos − shift): out = R(Σ · factor), Σ the float sum
    o: int
    source: str               # the 4-D tensor summed
    nodes: list[onnx.NodeProto]


def spell_gap(source: str, mult: int, shift: int, ipos: int, o: int, prefix: str):
    """GlobalAveragePool as the DPU computes it (POOL avg over the whole map, docs/isa.md):
    ``out = R(Σ_int · mult, shift)`` with Σ_int = Σ · 2^ipos. Spelled: ReduceSum over H, W (exact
    in float32: |Σ_int| < 2^24) → Cast(double) → Mul(mult · 2^(ipos − shift)) → Add(1/2) →
    Floor → Mul(2^-o) → Cast(float). → (nodes, inits, float output name)."""
    nodes, inits = [], []

    def c(name, val, dt):
        inits.append(numpy_helper.from_array(np.array(val, dt), f"{prefix}_{name}"))
        return f"{prefix}_{name}"

    def n(op, ins, name, **kw):
        nodes.append(helper.make_node(op, ins, [f"{prefix}_{name}"], name=f"{prefix}_{name}", **kw))
        return f"{prefix}_{name}"

    s = n("ReduceSum", [source, c("axes", [2, 3], np.int64)], "sum", keepdims=1)
    sd = n("Cast", [s], "sumd", to=TensorProto.DOUBLE)
    z = n("Mul", [sd, c("m", mult * 2.0 ** (ipos - shift), np.float64)], "z")
    y = n("Floor", [n("Add", [z, c("half", 0.5, np.float64)], "zh")], "y")
    yo = n("Mul", [y, c("so", 2.0 ** -o, np.float64)], "yo")
    return nodes, inits, n("Cast", [yo], "out", to=TensorProto.FLOAT)


def match_gap(name: str, prod: dict, const) -> SpelledPool | None:
    """The spell_gap chain ending in ``name``, or None."""
    chain = []

    step, cval = _walker(prod, const, chain)

    try:
        out = step(name, "Cast")
        yo = step(out.input[0], "Mul")
        so = cval(yo, 1)
        y = step(yo.input[0], "Floor")
        zh = step(y.input[0], "Add")
        z = step(zh.input[0], "Mul")
        m = cval(z, 1)
        sd = step(z.input[0], "Cast")
        s = step(sd.input[0], "ReduceSum")
        axes = const(s.input[1]) if len(s.input) > 1 else None
        if cval(zh, 1) != 0.5 or axes is None or sorted(int(a) % 4 for a in axes.reshape(-1)) != [2, 3]:
            return None
        keep = next((a.i for a in s.attribute if a.name == "keepdims"), 1)
        if keep != 1 or not so > 0:
            return None
    except LookupError:
        return None
    o = -int(round(np.log2(so)))
    if 2.0 ** -o != so:
        return None
    return SpelledPool(m, o, s.input[0], chain[::-1])
