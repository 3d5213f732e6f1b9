"""Multiply-accumulate counts per node (Conv, ConvTranspose, MatMul, Gemm); others count 0."""

from __future__ import annotations

import numpy as np
import onnx

from lsc.ir.graph import attr, value_shapes


def node_macs(node: onnx.NodeProto, shapes: dict[str, tuple]) -> int:
    op = node.op_type
    try:
        if op == "Conv":
            w = shapes[node.input[1]]
            y = shapes[node.output[0]]
            # MACs = output elements × (ic/groups × kh × kw)
            return int(np.prod(y)) * int(np.prod(w[1:]))
        if op == "ConvTranspose":
            x = shapes[node.input[0]]
            w = shapes[node.input[1]]
            return int(np.prod(x)) * int(np.prod(w[1:]))
        if op in ("MatMul", "Gemm"):
            a = shapes[node.input[0]]
            y = shapes[node.output[0]]
            k = a[-1] if not (op == "Gemm" and attr(node, "transA", 0)) else a[-2]
            return int(np.prod(y)) * int(k)
    except (KeyError, TypeError, IndexError):
        return 0
    return 0


def total_macs(model: onnx.ModelProto) -> int:
    shapes = value_shapes(model)
    return int(sum(node_macs(n, shapes) for n in model.graph.node))
