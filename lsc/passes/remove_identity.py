"""remove-identity: drop nodes whose output equals one of their inputs.

Rules (each counted separately in ``stats["rules"]``):

- ``identity``: ``Identity(x) = x``.
- ``dropout``: ``Dropout(x, ratio, training_mode)`` is ``x`` in inference form, i.e. when
  ``training_mode`` is absent or a constant ``False`` (opset 12+; before that there is no
  training input and the op is inference-only). Removed only when the ``mask`` output is
  absent or read by no one (otherwise it would have to be materialized).
- ``cast-noop``: ``Cast(x, to=T)`` where ``x`` already has element type ``T``.
- ``reshape-noop``: ``Reshape(x, s)`` where ``x`` has a static shape and the constant shape
  ``s``, resolved with the ONNX rules (``0`` copies the input dim unless ``allowzero=1``,
  one ``-1`` takes the remaining size), equals that shape.

Preconditions: value_info from shape inference (the pass manager keeps it current) for the
dtype/shape-based rules; without it those rules report a near miss and do nothing.

Graph output names are preserved: when the removed node's output is a graph output, the
producer of its input is renamed to that output name instead (and every reader of the old
name follows). When that is impossible (the input is a graph input, an initializer, or itself
a graph output) the node stays and the reason is recorded.

``GraphEditor`` is the incremental editing helper the other semantics-preserving passes share:
it keeps producer/consumer maps current per edit (no rebuild per rewrite) and deletes dead
nodes in one sweep at ``commit()``.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import onnx
from onnx import numpy_helper

from lsc.ir.graph import NameGen, attr, constant_node_value, topological_sort
from lsc.passes.base import Pass, PassContext, PassResult, register


class GraphEditor:
    """Incremental edits over one graph: alias/rename tensors, remove and add nodes.

    Maps are kept current after every edit in O(degree); ``commit()`` writes the node list
    back once. Nodes are tracked by ``id()`` of their protobuf wrapper, which is stable while
    the graph is not rebuilt.
    """

    def __init__(self, graph: onnx.GraphProto):
        self.graph = graph
        self.nodes: list[onnx.NodeProto] = list(graph.node)
        self.dead: set[int] = set()
        self.producer: dict[str, onnx.NodeProto] = {}
        self.consumers: dict[str, list[onnx.NodeProto]] = defaultdict(list)
        for node in self.nodes:
            self._index(node)
        self.outputs = [o.name for o in graph.output]
        self.output_set = set(self.outputs)
        self.graph_inputs = {i.name for i in graph.input}
        self.inits = {t.name: t for t in graph.initializer}
        self.names = NameGen(graph)
        self._new_inits: list[onnx.TensorProto] = []
        self._has_subgraphs = any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
                                  for n in self.nodes for a in n.attribute)

    def _index(self, node: onnx.NodeProto) -> None:
        for out in node.output:
            if out:
                self.producer[out] = node
        for inp in node.input:
            if inp:
                self.consumers[inp].append(node)

    # -- queries -------------------------------------------------------------------------
    def alive(self, node: onnx.NodeProto) -> bool:
        return id(node) not in self.dead

    def readers(self, name: str) -> list[onnx.NodeProto]:
        """Live nodes reading ``name`` (one entry per node, however many slots)."""
        seen, result = set(), []
        for n in self.consumers.get(name, ()):
            if id(n) not in self.dead and id(n) not in seen and name in n.input:
                seen.add(id(n))
                result.append(n)
        return result

    def only_consumer(self, name: str, node: onnx.NodeProto) -> bool:
        """True when ``node`` is the single reader of ``name`` and it is no graph output."""
        if name in self.output_set:
            return False
        readers = self.readers(name)
        return len(readers) == 1 and readers[0] is node

    def const(self, name: str) -> np.ndarray | None:
        if name in self.inits:
            return numpy_helper.to_array(self.inits[name])
        p = self.producer.get(name)
        if p is not None and id(p) not in self.dead and p.op_type == "Constant":
            try:
                return constant_node_value(p)
            except ValueError:
                return None
        return None

    # -- edits ---------------------------------------------------------------------------
    def remove(self, node: onnx.NodeProto) -> None:
        self.dead.add(id(node))
        for out in node.output:
            if self.producer.get(out) is node:
                del self.producer[out]

    def add_node(self, node: onnx.NodeProto) -> onnx.NodeProto:
        self.nodes.append(node)
        node = self.nodes[-1]
        self._index(node)
        return node

    def add_initializer(self, base: str, value: np.ndarray) -> str:
        name = self.names(base)
        t = numpy_helper.from_array(np.asarray(value), name)
        self._new_inits.append(t)
        self.inits[name] = t
        return name

    def replace_uses(self, old: str, new: str) -> None:
        """Every live reader of ``old`` reads ``new`` instead (graph outputs untouched)."""
        for n in self.readers(old):
            for i, inp in enumerate(n.input):
                if inp == old:
                    n.input[i] = new
            self.consumers[new].append(n)
            if self._has_subgraphs:
                _rename_in_subgraphs(n, old, new)
        self.consumers.pop(old, None)

    def can_alias(self, out: str, src: str) -> str | None:
        """Why ``out`` cannot be made an alias of ``src`` (None when it can)."""
        if out not in self.output_set:
            return None
        if src in self.output_set:
            return f"{src!r} and {out!r} are both graph outputs"
        if src in self.graph_inputs:
            return f"graph output {out!r} would be the graph input {src!r}"
        if src in self.inits or src not in self.producer:
            return f"graph output {out!r} would be the constant {src!r}"
        if self.producer[src].op_type == "Constant":
            return f"graph output {out!r} would be the Constant {src!r}"
        return None

    def alias(self, out: str, src: str) -> None:
        """Make every use of ``out`` read ``src``: the caller has removed ``out``'s producer.

        If ``out`` is a graph output, ``src``'s producer is renamed to ``out`` instead, so the
        graph output keeps its name (call ``can_alias`` first).
        """
        if out not in self.output_set:
            self.replace_uses(out, src)
            return
        prod = self.producer.pop(src)
        for i, o in enumerate(prod.output):
            if o == src:
                prod.output[i] = out
        self.producer[out] = prod
        self.replace_uses(src, out)

    def rename_output(self, node: onnx.NodeProto, index: int, new: str) -> None:
        """Rename ``node.output[index]`` to a name no one reads yet (e.g. a removed node's output)."""
        old = node.output[index]
        if self.producer.get(old) is node:
            del self.producer[old]
        node.output[index] = new
        self.producer[new] = node

    def commit(self) -> None:
        """Write the live node list and new initializers back into the graph.

        Nodes added by ``add_node`` are placed by a stable topological sort.
        """
        g = self.graph
        live = [n for n in self.nodes if id(n) not in self.dead]
        added = len(self.nodes) != len(g.node)
        del g.node[:]
        g.node.extend(live)
        if self._new_inits:
            g.initializer.extend(self._new_inits)
        if added:
            topological_sort(g)
        self.__init__(g)


def _rename_in_subgraphs(node: onnx.NodeProto, old: str, new: str) -> None:
    for a in node.attribute:
        graphs = [a.g] if a.type == onnx.AttributeProto.GRAPH else (
            list(a.graphs) if a.type == onnx.AttributeProto.GRAPHS else [])
        for sub in graphs:
            local = {i.name for i in sub.input} | {t.name for t in sub.initializer}
            if old in local:
                continue
            for n in sub.node:
                for i, inp in enumerate(n.input):
                    if inp == old:
                        n.input[i] = new
                _rename_in_subgraphs(n, old, new)
            for o in sub.output:
                if o.name == old:
                    o.name = new


def bypass(ed: GraphEditor, node: onnx.NodeProto, src: str, out: str) -> str | None:
    """Remove ``node`` and let the readers of its output ``out`` read ``src`` instead.

    Returns None on success or the reason the node has to stay.
    """
    reason = ed.can_alias(out, src)
    if reason:
        return reason
    ed.remove(node)
    ed.alias(out, src)
    return None


def static_shape(shapes: dict[str, tuple], name: str) -> tuple[int, ...] | None:
    s = shapes.get(name)
    if s is None or any(d is None for d in s):
        return None
    return tuple(int(d) for d in s)


def resolve_reshape(in_shape: tuple[int, ...], target: np.ndarray,
                    allowzero: int = 0) -> tuple[int, ...] | None:
    """The output shape of ``Reshape(x: in_shape, target)``; None if the reshape is invalid."""
    dims = [int(d) for d in np.asarray(target).reshape(-1)]
    out = []
    infer = -1
    for i, d in enumerate(dims):
        if d == 0 and not allowzero:
            if i >= len(in_shape):
                return None
            out.append(in_shape[i])
        elif d == -1:
            if infer >= 0:
                return None
            infer = i
            out.append(1)
        else:
            out.append(d)
    total = int(np.prod(in_shape, dtype=np.int64))
    known = int(np.prod(out, dtype=np.int64))
    if infer >= 0:
        if known == 0 or total % known:
            return None
        out[infer] = total // known
    elif known != total:
        return None
    return tuple(out)


def _dropout_inference(node: onnx.NodeProto, ed: GraphEditor) -> str | None:
    """None if the Dropout is in inference form, else why it is not."""
    if len(node.input) >= 3 and node.input[2]:
        mode = ed.const(node.input[2])
        if mode is None:
            return "training_mode is not a constant"
        if bool(np.asarray(mode).reshape(-1)[0]):
            return "training_mode is True"
    return None


@register
class RemoveIdentity(Pass):
    """Identity / inference Dropout / same-type Cast / same-shape Reshape → their input."""

    name = "remove-identity"
    description = "drop Identity, inference Dropout, no-op Cast and no-op Reshape"
    max_iterations = 4

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        from lsc.ir.graph import value_dtypes, value_shapes

        ed = GraphEditor(model.graph)
        shapes = value_shapes(model)
        dtypes = value_dtypes(model)
        counts = {"identity": 0, "dropout": 0, "cast-noop": 0, "reshape-noop": 0}
        misses: list[str] = []
        for node in list(ed.nodes):
            if not ed.alive(node) or not node.input or not node.output:
                continue
            op, rule, reason = node.op_type, None, None
            if node.domain not in ("", "ai.onnx"):
                continue
            if op == "Identity":
                rule = "identity"
            elif op == "Dropout":
                rule = "dropout"
                reason = _dropout_inference(node, ed)
                if reason is None and len(node.output) > 1 and node.output[1] and \
                        (ed.readers(node.output[1]) or node.output[1] in ed.output_set):
                    reason = "its mask output is used"
            elif op == "Cast":
                to = attr(node, "to")
                src_t = dtypes.get(node.input[0], 0)
                if not src_t:
                    reason = "input dtype unknown"
                elif src_t != to:
                    continue
                rule = "cast-noop"
            elif op == "Reshape":
                rule = "reshape-noop"
                reason = _reshape_noop_reason(node, ed, shapes)
                if reason == "":
                    continue
            else:
                continue
            if reason is None:
                reason = bypass(ed, node, node.input[0], node.output[0])
            if reason is None:
                counts[rule] += 1
            elif len(misses) < 20:
                misses.append(f"{rule} {node.name or node.op_type}: {reason}")
        changes = sum(counts.values())
        if changes:
            ed.commit()
        stats = {"rules": counts}
        if ctx.debug and misses:
            stats["near_misses"] = misses
        return PassResult(model, changes, stats)


def _reshape_noop_reason(node: onnx.NodeProto, ed: GraphEditor, shapes) -> str | None:
    """None: the Reshape is a no-op; "": not a candidate; else a near-miss reason."""
    in_shape = static_shape(shapes, node.input[0])
    if in_shape is None:
        return "input shape not static"
    target = ed.const(node.input[1]) if len(node.input) > 1 else None
    if target is None:
        out_shape = static_shape(shapes, node.output[0])
        if out_shape is not None and out_shape == in_shape:
            return None
        return "shape input not constant"
    resolved = resolve_reshape(in_shape, target, int(attr(node, "allowzero", 0)))
    if resolved is None or resolved != in_shape:
        return ""
    return None
