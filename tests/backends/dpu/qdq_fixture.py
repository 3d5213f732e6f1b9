"""A small power-of-two QDQ inserter for DPU-backend tests (follows quantized-model-contract.md).

It quantizes *every* DPU-style op of a float model: the graph inputs on entry, each op's
output after its fused activation (Conv + Relu/Clip/LeakyRelu/HardSwish/HardSigmoid,
Add + Relu), Conv weights (int8) and biases (int32 at wpos + ipos). Positions are
NonOverflow over one calibration batch: the largest pos with max|x| · 2^pos <= 127.
Concat inputs and output share the smallest of their positions; MaxPool / Resize outputs
take their input's position.
"""

from __future__ import annotations

import math

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from lsc.ir.graph import consumers, initializer_map, producers
from lsc.ir.ort import make_session, with_outputs

ACTS = {"Relu", "Clip", "LeakyRelu", "HardSwish", "HardSigmoid"}
QUANT_OPS = {"Conv", "ConvTranspose", "Add", "Mul", "MaxPool", "AveragePool", "GlobalAveragePool", "Resize",
             "Concat", "Split"}
KEEP_POS = {"MaxPool", "Resize"}


def _pos(m: float) -> int:
    return 8 if m <= 0 else int(math.floor(math.log2(127.0 / m)))


def _round_away(x):
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def quantize_model(model: onnx.ModelProto, feeds: dict[str, np.ndarray], skip: set[str] = frozenset()) -> onnx.ModelProto:
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    prod, cons = producers(g), consumers(g)
    inits = initializer_map(g)
    outs = {o.name for o in g.output}
    points: list[tuple[str, str]] = []            # (tensor, kind) kind: "in" | op type
    for node in g.node:
        if node.op_type not in QUANT_OPS or node.name in skip:
            continue
        t = node.output[0]
        users = cons.get(t, [])
        if node.op_type in ("Conv", "ConvTranspose", "Add") and len(users) == 1 and users[0].op_type in ACTS \
                and t not in outs and (node.op_type != "Add" or users[0].op_type == "Relu"):
            t = users[0].output[0]
        if node.op_type == "Split":
            points.extend((o, "Split") for o in node.output)
            continue
        points.append((t, node.op_type))
    for v in g.input:
        if v.name not in inits:
            points.insert(0, (v.name, "in"))
    names = [t for t, _ in points]
    ref = make_session(with_outputs(model, names)).run(names, feeds)
    pos = {t: _pos(float(np.abs(v).max())) for t, v in zip(names, ref)}
    for _ in range(8):                             # shared positions, to a fixed point
        for node in g.node:
            if node.name in skip:
                continue
            if node.op_type in KEEP_POS | {"Split"} and node.input[0] in pos and all(o in pos for o in node.output):
                p = min([pos[node.input[0]]] + [pos[o] for o in node.output])
                for o in [node.input[0], *node.output]:
                    pos[o] = p
            if node.op_type == "Concat" and node.output[0] in pos and all(i in pos for i in node.input):
                p = min([pos[i] for i in node.input] + [pos[node.output[0]]])
                for i in list(node.input) + [node.output[0]]:
                    pos[i] = p
    new_nodes, new_inits = [], []

    def scale(name, p, dtype=TensorProto.FLOAT):
        new_inits.append(numpy_helper.from_array(np.array(2.0 ** -p, np.float32), name + "_scale"))
        zp = np.array(0, np.int32 if dtype == TensorProto.INT32 else np.int8)
        new_inits.append(numpy_helper.from_array(zp, name + "_zp"))
        return [name + "_scale", name + "_zp"]

    rename = {}
    for t in names:
        if t in rename.values():
            continue
        is_input = prod.get(t) is None
        src = t if is_input else t + "_f"
        dq_out = t + "_dq" if is_input else t
        if not is_input:
            for o_i, o in enumerate(prod[t].output):
                if o == t:
                    prod[t].output[o_i] = src
        new_nodes.append((t, [helper.make_node("QuantizeLinear", [src] + scale(t, pos[t]), [t + "_q"], name=t + "_Q"),
                              helper.make_node("DequantizeLinear", [t + "_q"] + scale(t + "_d", pos[t]), [dq_out],
                                               name=t + "_DQ")]))
        if is_input:
            rename[t] = dq_out
    for node in g.node:
        for i, inp in enumerate(node.input):
            if inp in rename:
                node.input[i] = rename[inp]
    # weights and biases
    for node in g.node:
        if node.op_type not in ("Conv", "ConvTranspose") or node.name in skip:
            continue
        x = node.input[0]
        ipos = pos.get(x[:-3] if x.endswith("_dq") else x)
        if ipos is None:
            continue
        w = numpy_helper.to_array(inits[node.input[1]])
        wpos = _pos(float(np.abs(w).max()))
        wq = np.clip(_round_away(w * 2.0 ** wpos), -128, 127).astype(np.int8)
        wn = node.input[1] + "_wq"
        new_inits.append(numpy_helper.from_array(wq, wn))
        new_nodes.append((None, [helper.make_node("DequantizeLinear", [wn] + scale(wn, wpos), [wn + "_dq"],
                                                  name=wn + "_DQ")]))
        node.input[1] = wn + "_dq"
        if len(node.input) > 2 and node.input[2]:
            b = numpy_helper.to_array(inits[node.input[2]])
            bq = _round_away(b * 2.0 ** (wpos + ipos)).astype(np.int32)
            bn = node.input[2] + "_bq"
            new_inits.append(numpy_helper.from_array(bq, bn))
            new_nodes.append((None, [helper.make_node("DequantizeLinear", [bn] + scale(bn, wpos + ipos, TensorProto.INT32),
                                                      [bn + "_dq"], name=bn + "_DQ")]))
            node.input[2] = bn + "_dq"
    nodes = list(g.node)
    for _, ns in new_nodes:
        nodes.extend(ns)
    del g.node[:]
    g.node.extend(nodes)
    g.initializer.extend(new_inits)
    from lsc.ir.graph import remove_unused_initializers, topological_sort
    topological_sort(g)
    remove_unused_initializers(g)
    return m


def make_model(nodes, inputs, outputs, inits, opset=17) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "t", inputs, outputs, [numpy_helper.from_array(v, k) for k, v in inits.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8
    return model


def vinfo(name, shape):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def conv_node(name, x, y, w, b, inits, rng, k=3, s=1, p=None, group=1):
    """Adds seeded weights for a Conv with ``w`` = (oc, ic/group) to ``inits``."""
    oc, icg = w
    inits[name + ".w"] = rng.normal(0, 1.0 / math.sqrt(icg * k * k), (oc, icg, k, k)).astype(np.float32)
    ins = [x, name + ".w"]
    if b:
        inits[name + ".b"] = rng.normal(0, 0.2, oc).astype(np.float32)
        ins.append(name + ".b")
    p = k // 2 if p is None else p
    return helper.make_node("Conv", ins, [y], name=name, kernel_shape=[k, k], strides=[s, s], pads=[p] * 4,
                            group=group)
