"""fold-constants: evaluate every node whose inputs are all constants.

One sweep in graph (topological) order keeps a table of known constant values (initializers,
``Constant`` nodes, and what earlier nodes of the sweep folded), so a chain of foldable nodes
folds in a single pass; the fixed-point loop of the manager (``max_iterations``) only matters
when folding made new shapes static (see below).

Rules (``stats["rules"]``; folded op types in ``stats["folded_ops"]``):

- ``constant-to-initializer``: a ``Constant`` node becomes an initializer of the same name.
- ``shape``: ``Shape``/``Size`` of a tensor with a static shape (see ``fold_shapes``).
- ``evaluate``: a deterministic default-domain node without subgraphs whose inputs are all
  constant is evaluated once with ``onnx.reference.ReferenceEvaluator`` on a one-node model
  (ONNX Runtime, optimizations off, when the reference fails or returns another dtype than
  shape inference declared); its outputs become initializers when something still reads them.
  This covers the shape arithmetic of dynamic exports (Gather, Unsqueeze/Squeeze, Concat,
  Range, Expand, ConstantOfShape, Cast, Reshape with computed shapes, Slice, Add/Sub/Mul/Div)
  and YOLO's meshgrid/arange anchor generation. A result larger than ``max_bytes`` (64 MiB;
  ``ctx.options["fold_constants_max_bytes"]`` overrides) is not folded and the skip is
  recorded with its reason in ``stats["skipped"]``; smaller Expand/Tile/Reshape results of
  constants are folded even when they are much bigger than their inputs.
- ``expand-noop``: ``Expand(x, s)`` of a non-constant ``x`` whose static shape already equals
  ``broadcast(shape(x), s)`` is ``x`` (the node goes, readers read ``x``).

``Reshape(x, s)`` with constant ``s`` but non-constant ``x`` is a real op and stays.

Shapes are propagated during the sweep: a kept node whose output shape is not static (a
Reshape whose target was computed, say) is re-inferred on its own with
``onnx.shape_inference.infer_node_outputs``, given the constants the sweep knows, so a
``Shape`` further down folds in the same sweep without re-running whole-model inference.
Random ops (``RandomNormal``... , ``Bernoulli``, ``Multinomial``) are never folded; neither
are nodes with subgraphs (If/Loop/Scan).

Graph outputs keep their names: a folded node whose output is a graph output becomes a
``Constant`` node producing that name.

Preconditions: nodes in topological order (ONNX requires it) and shape inference results in
value_info. When a ``Shape``/``Size`` remains whose input shape is not static and the sweep
changed something, the next iteration re-runs whole-model shape inference first (once per
iteration, never per node).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

from lsc.ir.graph import value_dtypes, value_shapes
from lsc.passes.base import Pass, PassContext, PassResult, infer_shapes, register
from lsc.passes.fold_shapes import is_shape_op, shape_value, static_input_shape
from lsc.passes.remove_identity import GraphEditor, bypass

MAX_FOLD_BYTES = 64 * 1024 * 1024

NONDETERMINISTIC = {"RandomNormal", "RandomUniform", "RandomNormalLike", "RandomUniformLike",
                    "Bernoulli", "Multinomial"}


# compute-heavy ops the pure-Python reference runs slowly: evaluated with ONNX Runtime directly
ORT_FIRST = {"Conv", "ConvTranspose", "ConvInteger", "QLinearConv", "MaxPool", "AveragePool",
             "LpPool", "Resize", "RoiAlign", "LSTM", "GRU", "RNN", "Einsum", "NonMaxSuppression"}


def _has_subgraph(node: onnx.NodeProto) -> bool:
    return any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
               for a in node.attribute)


def _opset(model: onnx.ModelProto) -> int:
    return _opset_of(model.opset_import)


def _one_node_model(node: onnx.NodeProto, values: list[np.ndarray], opset: int,
                    ir_version: int, expected: list[int | None]) -> onnx.ModelProto:
    names = [f"in{i}" if name else "" for i, name in enumerate(node.input)]
    n = onnx.NodeProto()
    n.CopyFrom(node)
    del n.input[:]
    n.input.extend(names)
    del n.output[:]
    n.output.extend(f"out{i}" if o else "" for i, o in enumerate(node.output))
    inits = [numpy_helper.from_array(np.asarray(v), nm)
             for nm, v in zip(names, values) if nm]
    outputs = [helper.make_tensor_value_info(o, e, None) if e else onnx.ValueInfoProto(name=o)
               for o, e in zip([o for o in n.output if o], expected)]
    g = helper.make_graph([n], "fold", [], outputs, initializer=inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)],
                             ir_version=ir_version)


def evaluate_node(node: onnx.NodeProto, values: list[np.ndarray], opset: int,
                  ir_version: int, expected: list[int | None]) -> list[np.ndarray]:
    """Outputs of ``node`` on constant ``values`` (reference first, ORT as fallback).

    ``expected`` holds the declared element type of each output (None: unknown); a reference
    result of another type is recomputed with ONNX Runtime, whose semantics are the project's
    reference.
    """
    from onnx.reference import ReferenceEvaluator

    model = _one_node_model(node, values, opset, ir_version, expected)
    if node.op_type in ORT_FIRST:
        return _run_ort(model)
    try:
        outs = ReferenceEvaluator(model).run(None, {})
        if any(o is None or isinstance(o, (list, tuple, dict)) for o in outs):
            raise ValueError("the result is a sequence, map or optional, not a tensor")
        outs = [np.asarray(o) for o in outs]
        if all(e is None or helper.np_dtype_to_tensor_dtype(o.dtype) == e
               for o, e in zip(outs, expected)):
            return outs
    except Exception:  # the reference lacks or rejects the op; ORT decides below
        pass
    return _run_ort(model)


def _run_ort(model: onnx.ModelProto) -> list[np.ndarray]:
    from lsc.ir.ort import make_session

    outs = make_session(model).run(None, {})
    if any(o is None or isinstance(o, (list, tuple, dict)) for o in outs):
        raise ValueError("the result is a sequence, map or optional, not a tensor")
    return [np.asarray(o) for o in outs]


SMALL_DATA = 4096  # elements: constants handed to per-node shape inference as data


def _infer_locally(node: onnx.NodeProto, shapes: dict, dtypes: dict, values: dict, inits: dict,
                   opset_imports, ir_version: int) -> None:
    """Fill ``shapes``/``dtypes`` for ``node``'s outputs by inferring this node alone."""
    types, data = {}, {}
    for name in node.input:
        if not name:
            continue
        shape, elem = shapes.get(name), dtypes.get(name)
        if shape is None or not elem:
            return
        types[name] = helper.make_tensor_type_proto(elem, list(shape))
        if name in values and values[name].size <= SMALL_DATA:
            data[name] = numpy_helper.from_array(np.asarray(values[name]), name)
        elif name in inits and int(np.prod(inits[name].dims, dtype=np.int64)) <= SMALL_DATA:
            data[name] = inits[name]
    try:
        schema = onnx.defs.get_schema(node.op_type, _opset_of(opset_imports), node.domain)
        out = onnx.shape_inference.infer_node_outputs(schema, node, types, data,
                                                      opset_imports=list(opset_imports),
                                                      ir_version=ir_version)
    except Exception:  # inference is best effort: the node simply stays unresolved
        return
    for name, tp in out.items():
        tt = tp.tensor_type
        if not tt.HasField("shape"):
            continue
        dims = tuple(d.dim_value if d.HasField("dim_value") else None for d in tt.shape.dim)
        known_before = shapes.get(name)
        if known_before is None or any(d is None for d in known_before):
            shapes[name] = dims
        if tt.elem_type and not dtypes.get(name):
            dtypes[name] = tt.elem_type


def _opset_of(opset_imports) -> int:
    for imp in opset_imports:
        if imp.domain in ("", "ai.onnx"):
            return imp.version
    return 17


def _broadcast(a: tuple[int, ...], b: tuple[int, ...]) -> tuple[int, ...] | None:
    r = max(len(a), len(b))
    a = (1,) * (r - len(a)) + tuple(a)
    b = (1,) * (r - len(b)) + tuple(b)
    out = []
    for x, y in zip(a, b):
        if x == y or y == 1:
            out.append(x)
        elif x == 1:
            out.append(y)
        else:
            return None
    return tuple(out)


def _nbytes(shape: tuple[int, ...] | None, elem_type: int | None) -> int | None:
    if shape is None or any(d is None for d in shape) or not elem_type:
        return None
    try:
        itemsize = np.dtype(helper.tensor_dtype_to_np_dtype(elem_type)).itemsize
    except (KeyError, TypeError, ValueError):
        return None
    return int(np.prod(shape, dtype=np.int64)) * itemsize


@register
class FoldConstants(Pass):
    """Evaluate all-constant nodes; Constant → initializer; no-op Expand of a tensor → it."""

    name = "fold-constants"
    description = "constant folding (shape arithmetic, anchors, Constant → initializer)"
    max_iterations = 4

    def __init__(self) -> None:
        self._reinfer = False

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        if self._reinfer:
            model = infer_shapes(model)
            self._reinfer = False
        max_bytes = int(ctx.options.get("fold_constants_max_bytes", MAX_FOLD_BYTES))
        g = model.graph
        shapes = value_shapes(model)
        dtypes = value_dtypes(model)
        opset, ir_version = _opset(model), model.ir_version
        ed = GraphEditor(g)
        inits = ed.inits
        values: dict[str, np.ndarray] = {}

        def known(name: str) -> bool:
            return name in values or name in inits

        def value(name: str) -> np.ndarray:
            if name not in values:
                values[name] = numpy_helper.to_array(inits[name])
            return values[name]

        folded: set[str] = set()  # outputs of removed nodes, materialized at the end
        counts = {"constant-to-initializer": 0, "shape": 0, "evaluate": 0, "expand-noop": 0}
        folded_ops: dict[str, int] = {}
        skipped: list[str] = []
        unresolved_shape_ops = 0
        for node in list(ed.nodes):
            if node.domain not in ("", "ai.onnx"):
                continue
            op = node.op_type
            label = node.name or op
            if op == "Constant":
                v = ed.const(node.output[0])
                if v is None:  # sparse or string constants stay as they are
                    continue
                values[node.output[0]] = v
                shapes[node.output[0]] = v.shape
                dtypes[node.output[0]] = helper.np_dtype_to_tensor_dtype(v.dtype)
                if node.output[0] not in ed.output_set:
                    ed.remove(node)
                    folded.add(node.output[0])
                    counts["constant-to-initializer"] += 1
                continue
            if op in NONDETERMINISTIC or _has_subgraph(node):
                continue
            if is_shape_op(node) and not known(node.input[0]):
                in_shape = static_input_shape(shapes, node.input[0])
                if in_shape is None:
                    unresolved_shape_ops += 1
                    continue
                values[node.output[0]] = shape_value(node, in_shape)
                shapes[node.output[0]] = values[node.output[0]].shape
                ed.remove(node)
                folded.add(node.output[0])
                counts["shape"] += 1
                continue
            inputs = [i for i in node.input if i]
            if not inputs or not all(known(i) for i in inputs):
                if op == "Expand" and not known(node.input[0]) and known(node.input[1]):
                    self._expand_noop(node, ed, shapes, value, counts, skipped)
                if ed.alive(node) and any(o and static_input_shape(shapes, o) is None
                                          for o in node.output):
                    _infer_locally(node, shapes, dtypes, values, inits, model.opset_import,
                                   ir_version)
                continue
            estimate = max((_nbytes(shapes.get(o), dtypes.get(o)) or 0 for o in node.output if o),
                           default=0)
            if estimate > max_bytes:
                skipped.append(f"{label} ({op}): output of {estimate} bytes exceeds {max_bytes}")
                continue
            try:
                outs = evaluate_node(node, [value(i) if i else None for i in node.input],
                                     opset, ir_version,
                                     [dtypes.get(o) or None for o in node.output if o])
            except Exception as exc:  # neither evaluator runs it: keep the node
                skipped.append(f"{label} ({op}): evaluation failed: {str(exc).splitlines()[0]}")
                continue
            if len(outs) != len([o for o in node.output if o]) or \
                    any(o.dtype.kind in "OUSV" for o in outs):
                skipped.append(f"{label} ({op}): result is not a numeric tensor")
                continue
            size = sum(o.nbytes for o in outs)
            if size > max_bytes:
                skipped.append(f"{label} ({op}): output of {size} bytes exceeds {max_bytes}")
                continue
            for name, out in zip([o for o in node.output if o], outs):
                values[name] = out
                folded.add(name)
                shapes[name] = out.shape
                dtypes[name] = helper.np_dtype_to_tensor_dtype(out.dtype)
            ed.remove(node)
            counts["evaluate"] += 1
            folded_ops[op] = folded_ops.get(op, 0) + 1
        changes = sum(counts.values())
        if changes:
            self._materialize(ed, folded, values)
            ed.commit()
            if unresolved_shape_ops:
                self._reinfer = True
        stats = {"rules": counts, "folded_ops": folded_ops}
        if skipped:
            stats["skipped"] = skipped[:50]
        return PassResult(model, changes, stats)

    @staticmethod
    def _expand_noop(node, ed: GraphEditor, shapes, value, counts, skipped) -> None:
        in_shape = static_input_shape(shapes, node.input[0])
        if in_shape is None:
            return
        target = tuple(int(d) for d in np.asarray(value(node.input[1])).reshape(-1))
        if _broadcast(in_shape, target) != in_shape:
            return
        reason = bypass(ed, node, node.input[0], node.output[0])
        if reason is None:
            counts["expand-noop"] += 1
        else:
            skipped.append(f"{node.name or node.op_type} (expand-noop): {reason}")

    @staticmethod
    def _materialize(ed: GraphEditor, folded: set[str], values: dict[str, np.ndarray]) -> None:
        """Folded values still read by a live node become initializers; graph outputs, Constants."""
        needed: set[str] = set()
        for n in ed.nodes:
            if ed.alive(n):
                needed.update(i for i in n.input if i in folded)
        for name in sorted(needed - ed.output_set):
            t = numpy_helper.from_array(np.asarray(values[name]), name)
            ed.graph.initializer.append(t)
        for name in ed.outputs:
            if name in folded:
                t = numpy_helper.from_array(np.asarray(values[name]), name)
                ed.add_node(helper.make_node("Constant", [], [name], value=t,
                                             name=ed.names(f"{name}_const")))
