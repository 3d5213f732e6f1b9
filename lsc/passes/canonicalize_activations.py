"""canonicalize-activations: one spelling per activation (HardSwish, HardSigmoid, Relu6).

Exporters spell the MobileNetV3 activations many ways; the target and the later passes match
one. Rules, applied in this order in every sweep (per-rule counts in ``stats["rules"]``,
near misses with reasons under ``--debug``):

1. ``relu6-minmax``: ``Min(Max(t, 0), 6)`` or ``Max(Min(t, 6), 0)`` (operands in any order)
   → ``Clip(t, 0, 6)``. ``Clip(t, 0, 6)`` (bounds as inputs, opset ≥ 11, or as attributes)
   IS Relu6 and is the canonical form: it is kept as it is.
2. ``hardsigmoid``: ``Clip(x + 3, 0, 6) / 6`` or ``Clip(x + 3, 0, 6) · (1/6)`` →
   ``HardSigmoid(x, alpha=1/6, beta=0.5)``, since ``clip(x+3, 0, 6)/6 = clip(x/6 + 1/2, 0, 1)``.
3. ``hardswish-product``: ``(x · Clip(x + 3, 0, 6)) / 6`` or ``… · (1/6)`` → ``HardSwish(x)``
   (``HardSwish(x) = x · clip(x/6 + 1/2, 0, 1)``; opset ≥ 14).
4. ``hardswish-hardsigmoid``: ``x · HardSigmoid(x, alpha=1/6, beta=0.5)`` → ``HardSwish(x)``;
   with rule 2 this also covers ``x · (Clip(x + 3, 0, 6)/6)``. A HardSigmoid of another
   tensor (a squeeze-excitation gate) stays a HardSigmoid.

Every commutative operand order is matched. Constants must be single-valued (|c − v| ≤ 1e-6)
and of rank ≤ the activation input's rank, so broadcasting cannot change the output shape.

Preconditions: intermediate tensors of a pattern must have exactly one reader and not be
graph outputs (otherwise the pattern is a near miss: rewriting would drop a value someone
needs). The pattern's last node is turned into the canonical node in place, so it keeps its
output name and graph position; the interior nodes are removed.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

from lsc.ir.graph import attr, constant_node_value, remove_unused_initializers, value_shapes
from lsc.passes.base import GraphView, RewriteRule, RuleSetPass, register

TOL = 1e-6
SIXTH = 1.0 / 6.0


def _rank(view: GraphView, name: str) -> int | None:
    shapes = getattr(view, "_lsc_shapes", None)
    if shapes is None:
        shapes = value_shapes(view.model)
        view._lsc_shapes = shapes
    s = shapes.get(name)
    return None if s is None else len(s)


def _scalar(view: GraphView, name: str, like: str) -> float | None:
    """The single value of constant ``name`` if broadcasting it against ``like`` keeps shape."""
    if not name:
        return None
    c = view.const(name)
    if c is None or c.size != 1 or not np.issubdtype(c.dtype, np.floating):
        return None
    rank = _rank(view, like)
    if c.ndim > (0 if rank is None else rank):
        return None
    return float(c.reshape(-1)[0])


def _is(v: float | None, target: float) -> bool:
    return v is not None and abs(v - target) <= TOL


def _single_use(view: GraphView, name: str, reader: onnx.NodeProto) -> bool:
    if name in view.outputs:
        return False
    users = view.consumers.get(name, [])
    return len(users) == 1 and users[0] is reader


def _producer(view: GraphView, name: str, op: str) -> onnx.NodeProto | None:
    p = view.producer.get(name)
    return p if p is not None and p.op_type == op and p.domain in ("", "ai.onnx") else None


def _split_const(view: GraphView, node: onnx.NodeProto):
    """For a binary node with one constant operand: (other operand, constant value)."""
    if len(node.input) != 2:
        return None, None
    a, b = node.input
    for var, cst in ((a, b), (b, a)):
        if view.const(var) is None:
            v = _scalar(view, cst, var)
            if v is not None:
                return var, v
    return None, None


def _clip_bounds(view: GraphView, clip: onnx.NodeProto) -> tuple[float | None, float | None]:
    """Clip's (min, max): attributes before opset 11, scalar constant inputs after."""
    if any(a.name in ("min", "max") for a in clip.attribute):
        return attr(clip, "min"), attr(clip, "max")
    x = clip.input[0]
    lo = _scalar(view, clip.input[1], x) if len(clip.input) > 1 else None
    hi = _scalar(view, clip.input[2], x) if len(clip.input) > 2 else None
    return lo, hi


def _relu6_of(view: GraphView, name: str, reader: onnx.NodeProto):
    """If ``name`` = Clip(t, 0, 6) read only by ``reader``: (clip node, t) or a reason str."""
    clip = _producer(view, name, "Clip")
    if clip is None:
        return None
    lo, hi = _clip_bounds(view, clip)
    if not (_is(lo, 0.0) and _is(hi, 6.0)):
        return f"Clip bounds ({lo}, {hi}) are not (0, 6)"
    if not _single_use(view, name, reader):
        return f"Clip output {name!r} has other consumers"
    return clip, clip.input[0]


def _plus3_of(view: GraphView, name: str, reader: onnx.NodeProto):
    """If ``name`` = Add(x, 3) read only by ``reader``: (add node, x) or a reason str."""
    add = _producer(view, name, "Add")
    if add is None:
        return "Clip input is not x + 3"
    x, v = _split_const(view, add)
    if x is None:
        return "Clip input is an Add without a scalar constant"
    if not _is(v, 3.0):
        return f"Add constant {v} is not 3"
    if not _single_use(view, name, reader):
        return f"Add output {name!r} has other consumers"
    return add, x


def _scale_by_sixth(view: GraphView, node: onnx.NodeProto):
    """``Div(t, 6)`` or ``Mul(t, 1/6)``: t, or None when ``node`` is no such scaling."""
    if node.domain not in ("", "ai.onnx"):
        return None
    if node.op_type == "Div":
        if view.const(node.input[0]) is None and _is(_scalar(view, node.input[1],
                                                              node.input[0]), 6.0):
            return node.input[0]
        return None
    if node.op_type == "Mul":
        t, v = _split_const(view, node)
        if t is not None and _is(v, SIXTH):
            return t
    return None


def _hard_sigmoid_chain(view: GraphView, t: str, reader: onnx.NodeProto):
    """``t`` = Clip(x+3, 0, 6) read by ``reader``: ([clip, add], x), a reason, or None."""
    r = _relu6_of(view, t, reader)
    if r is None or isinstance(r, str):
        return r
    clip, s = r
    a = _plus3_of(view, s, clip)
    if isinstance(a, str):
        return a
    add, x = a
    return [clip, add], x


def _become(view: GraphView, node: onnx.NodeProto, op_type: str, inputs: list[str],
            remove: list[onnx.NodeProto], **attrs) -> int:
    """Turn ``node`` into ``op_type(inputs)`` in place, drop ``remove``; returns changes."""
    node.op_type = op_type
    node.domain = ""
    del node.input[:]
    node.input.extend(inputs)
    del node.attribute[:]
    node.attribute.extend(helper.make_attribute(k, v) for k, v in attrs.items())
    for n in remove:
        view.graph.node.remove(n)
    return 1 + len(remove)


def _opset(view: GraphView) -> int:
    for imp in view.model.opset_import:
        if imp.domain in ("", "ai.onnx"):
            return imp.version
    return 0


class Relu6MinMax(RewriteRule):
    name = "relu6-minmax"

    def match(self, node, view):
        if node.op_type not in ("Min", "Max") or node.domain not in ("", "ai.onnx"):
            return None
        outer_bound, inner_op, inner_bound = ((6.0, "Max", 0.0) if node.op_type == "Min"
                                              else (0.0, "Min", 6.0))
        a, v = _split_const(view, node)
        if a is None:
            return None
        inner = _producer(view, a, inner_op)
        if inner is None:
            return None
        t, w = _split_const(view, inner)
        if t is None:
            return None
        lo, hi = (w, v) if node.op_type == "Min" else (v, w)
        if not (_is(v, outer_bound) and _is(w, inner_bound)):
            return f"{inner_op}/{node.op_type} bounds ({lo}, {hi}) are not (0, 6)"
        if not _single_use(view, a, node):
            return f"{inner_op} output {a!r} has other consumers"
        return node, inner, t

    def rewrite(self, match, view):
        node, inner, t = match
        dtype = view.const(next(i for i in node.input if view.const(i) is not None)).dtype
        lo = view.names(f"{node.name or 'relu6'}_min")
        hi = view.names(f"{node.name or 'relu6'}_max")
        view.graph.initializer.extend([numpy_helper.from_array(np.array(0, dtype), lo),
                                       numpy_helper.from_array(np.array(6, dtype), hi)])
        return _become(view, node, "Clip", [t, lo, hi], [inner])


class HardSigmoidFromClip(RewriteRule):
    name = "hardsigmoid"

    def match(self, node, view):
        t = _scale_by_sixth(view, node)
        if t is None:
            return None
        chain = _hard_sigmoid_chain(view, t, node)
        if chain is None or isinstance(chain, str):
            return chain
        interior, x = chain
        return node, interior, x

    def rewrite(self, match, view):
        node, interior, x = match
        return _become(view, node, "HardSigmoid", [x], interior, alpha=SIXTH, beta=0.5)


class HardSwishProduct(RewriteRule):
    name = "hardswish-product"

    def match(self, node, view):
        m = _scale_by_sixth(view, node)
        if m is None:
            return None
        mul = _producer(view, m, "Mul")
        if mul is None or len(mul.input) != 2:
            return None
        reason = None
        for x, r in ((mul.input[0], mul.input[1]), (mul.input[1], mul.input[0])):
            chain = _hard_sigmoid_chain(view, r, mul)
            if chain is None:
                continue
            if isinstance(chain, str):
                reason = chain
                continue
            interior, cx = chain
            if cx != x:
                reason = "the Mul's other operand is not the Clip's x"
                continue
            if not _single_use(view, m, node):
                return f"Mul output {m!r} has other consumers"
            if _opset(view) < 14:
                return "HardSwish needs opset >= 14"
            return node, [mul] + interior, x
        return reason

    def rewrite(self, match, view):
        node, interior, x = match
        return _become(view, node, "HardSwish", [x], interior)


class HardSwishFromHardSigmoid(RewriteRule):
    name = "hardswish-hardsigmoid"

    def match(self, node, view):
        if node.op_type != "Mul" or node.domain not in ("", "ai.onnx") or len(node.input) != 2:
            return None
        for x, h in ((node.input[0], node.input[1]), (node.input[1], node.input[0])):
            hs = _producer(view, h, "HardSigmoid")
            if hs is None or hs.input[0] != x:
                continue
            alpha, beta = attr(hs, "alpha", 0.2), attr(hs, "beta", 0.5)
            if not (_is(alpha, SIXTH) and _is(beta, 0.5)):
                return f"HardSigmoid alpha={alpha:.6g} beta={beta:.6g} is not (1/6, 0.5)"
            if not _single_use(view, h, node):
                return f"HardSigmoid output {h!r} has other consumers"
            if _opset(view) < 14:
                return "HardSwish needs opset >= 14"
            return node, hs, x
        return None

    def rewrite(self, match, view):
        node, hs, x = match
        return _become(view, node, "HardSwish", [x], [hs])


@register
class CanonicalizeActivations(RuleSetPass):
    """Relu6 / HardSigmoid / HardSwish spellings → Clip(0,6) / HardSigmoid / HardSwish."""

    name = "canonicalize-activations"
    description = "x*clip(x+3,0,6)/6 → HardSwish, clip(x+3,0,6)/6 → HardSigmoid, min/max → Clip"
    max_iterations = 3
    rules = [Relu6MinMax(), HardSigmoidFromClip(), HardSwishProduct(), HardSwishFromHardSigmoid()]

    @property
    def view_class(self):
        return _FastView

    def finish(self, model: onnx.ModelProto) -> None:
        _drop_orphaned_constants(model.graph)


class _FastView(GraphView):
    """GraphView with a Constant-node index and a constant-value cache, rebuilt on ``refresh``."""

    def refresh(self) -> None:
        super().refresh()
        self.constant_nodes = {n.output[0]: n for n in self.graph.node
                               if n.op_type == "Constant" and n.output}
        self._cache: dict[str, np.ndarray | None] = {}

    def const(self, name: str) -> np.ndarray | None:
        if name in self._cache:
            return self._cache[name]
        value = None
        if name in self.inits:
            value = numpy_helper.to_array(self.inits[name])
        elif name in self.constant_nodes:
            try:
                value = constant_node_value(self.constant_nodes[name])
            except ValueError:
                value = None
        self._cache[name] = value
        return value


def _drop_orphaned_constants(graph: onnx.GraphProto) -> None:
    """Constants only the removed interior nodes read (the 3, 0, 6, 1/6 operands) go too."""
    read = {o.name for o in graph.output}
    for n in graph.node:
        read.update(n.input)
    keep = [n for n in graph.node if n.op_type != "Constant" or n.output[0] in read]
    if len(keep) != len(graph.node):
        del graph.node[:]
        graph.node.extend(keep)
    remove_unused_initializers(graph)
