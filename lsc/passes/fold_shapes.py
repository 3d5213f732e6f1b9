"""fold-shapes: ``Shape``/``Size`` of statically-shaped tensors become constants.

Math: for ``x`` with static shape ``(d0, ..., d{r-1})``

- ``Shape(x, start=s, end=e)`` (opset 15 added ``start``/``end``; negative values count from
  the back, both are clamped to ``[0, r]``) = ``int64[d_s, ..., d_{e-1}]``;
- ``Size(x)`` = ``int64(prod d_i)`` (a scalar).

The value becomes an initializer named as the node's output; the node is removed. A
``Shape``/``Size`` that is a graph output stays (graph outputs must be produced by nodes).

Preconditions: shape inference ran (the importer pins the input shapes and infers; the pass
manager re-infers after every changing pass). A tensor whose shape has an unknown or symbolic
dim is left alone (reported as a near miss).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import numpy_helper

from lsc.ir.graph import attr, value_shapes
from lsc.passes.base import Pass, PassContext, PassResult, register


def shape_value(node: onnx.NodeProto, in_shape: tuple[int, ...]) -> np.ndarray:
    """The constant a ``Shape`` or ``Size`` node yields for an input of ``in_shape``."""
    if node.op_type == "Size":
        return np.array(int(np.prod(in_shape, dtype=np.int64)), dtype=np.int64)
    r = len(in_shape)
    start = int(attr(node, "start", 0))
    end = attr(node, "end", None)
    end = r if end is None else int(end)
    start = min(max(start + r if start < 0 else start, 0), r)
    end = min(max(end + r if end < 0 else end, 0), r)
    return np.array(in_shape[start:end], dtype=np.int64)


def is_shape_op(node: onnx.NodeProto) -> bool:
    return node.op_type in ("Shape", "Size") and node.domain in ("", "ai.onnx")


def static_input_shape(shapes: dict[str, tuple], name: str) -> tuple[int, ...] | None:
    s = shapes.get(name)
    if s is None or any(d is None for d in s):
        return None
    return tuple(int(d) for d in s)


@register
class FoldShapes(Pass):
    """Shape/Size of a tensor with a static shape → an int64 initializer."""

    name = "fold-shapes"
    description = "replace Shape/Size of statically-shaped tensors by constants"

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        g = model.graph
        shapes = value_shapes(model)
        outputs = {o.name for o in g.output}
        keep, new_inits, misses = [], [], []
        counts = {"Shape": 0, "Size": 0}
        for node in g.node:
            if not is_shape_op(node) or node.output[0] in outputs:
                keep.append(node)
                continue
            in_shape = static_input_shape(shapes, node.input[0])
            if in_shape is None:
                keep.append(node)
                if len(misses) < 20:
                    misses.append(f"{node.name or node.op_type}: shape of {node.input[0]!r} "
                                  f"is not static")
                continue
            new_inits.append(numpy_helper.from_array(shape_value(node, in_shape), node.output[0]))
            counts[node.op_type] += 1
        changes = sum(counts.values())
        if changes:
            del g.node[:]
            g.node.extend(keep)
            g.initializer.extend(new_inits)
        stats = {"rules": counts}
        if ctx.debug and misses:
            stats["near_misses"] = misses
        return PassResult(model, changes, stats)
