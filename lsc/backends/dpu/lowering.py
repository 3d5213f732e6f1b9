"""quantized.onnx → DPU layers and an ordered list of DPU / CPU segments.

Preconditions: the model follows docs/quantized-model-contract.md (power-of-two scalar
Q/DQ, int8 activations and weights, int32 biases), batch 1, static shapes.

A *DPU tensor* is the int8 output of a QuantizeLinear with a scalar power-of-two scale and
int8 zero point 0; its position is ``-log2(scale)``. A *layer* is one DPU operation that
reads DPU tensors through their DequantizeLinear and writes one DPU tensor through its
QuantizeLinear, with the contract's fused patterns (Conv + Relu | Clip(0,6) |
LeakyRelu(26/256) | HardSwish | HardSigmoid(1/6, 1/2); Add + Relu). A QuantizeLinear whose
float input comes from anything else is an *entry*: the host quantizes that float input
exactly like ONNX QuantizeLinear (round half to even, saturate) into the tensor's arena
slot. A DequantizeLinear read by anything but a layer is an *exit*: the host multiplies the
int8 tensor by its scale.

Every node that is not part of a layer, entry or exit runs on the CPU (ONNX Runtime); a node
that looks like a DPU op but cannot be lowered is listed in ``fallbacks`` with the reason.

Segments: each node's level is the largest level of its producers, plus one where the
producer's device differs; nodes of one (level, device) form a segment, and segments run in
(level, DPU before CPU) order. No node depends on a node of a later segment, because a
dependency on another device always raises the level.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
import onnx
from onnx import helper

from lsc.backends.dpu import capability as cap
from lsc.backends.dpu import hard_act, isa, kernels, position_rules
from lsc.backends.dpu.act import Act
from lsc.backends.dpu.layers import (ActLayer, ConcatLayer, ConvLayer, DeconvLayer, DwConvLayer, ElewLayer,
                                     Layer, PadLayer, PoolLayer, SliceLayer, UpsampleLayer)
from lsc.errors import LscInputError, LscInternalError
from lsc.ir.context import GraphContext
from lsc.ir.graph import attr, topological_sort
from lsc.ir.ops import ACTIVATION_OPS
from lsc.ir.partition import Device, PartitionResult, Support


@dataclass
class TensorInfo:
    name: str
    h: int
    w: int
    c: int
    pos: int

    @property
    def nbytes(self) -> int:
        return self.h * self.w * self.c


@dataclass
class Segment:
    index: int
    device: str                            # "DPU" | "CPU"
    nodes: list[onnx.NodeProto]
    layers: list[Layer] = field(default_factory=list)
    entries: list[tuple[str, str]] = field(default_factory=list)   # (float input name, dpu tensor)
    exits: list[tuple[str, str]] = field(default_factory=list)     # (dpu tensor, float output name)
    inputs: list[str] = field(default_factory=list)                 # CPU: float names read
    outputs: list[str] = field(default_factory=list)                # CPU: names produced for others
    model: onnx.ModelProto | None = None


@dataclass
class Lowered:
    tensors: dict[str, TensorInfo]
    segments: list[Segment]
    fallbacks: list[dict]
    graph_inputs: list[dict]
    graph_outputs: list[dict]
    opset: int
    exit_shapes: dict[str, list[int]] = field(default_factory=dict)   # exits that are not 4-D


class _Skip(Exception):
    """A node the lowering cannot turn into a layer (message = the reason, ``rule`` = the rule
    or quantization property it breaks)."""

    def __init__(self, msg: str, rule: str = "lowering"):
        super().__init__(msg)
        self.rule = rule


class QdqContext(GraphContext):
    """A GraphContext of a Q/DQ model that sees a DequantizeLinear of a constant as that
    constant (dequantized), so the rule predicates read quantized weights and operands as
    they read the float model's."""

    def is_const(self, name: str) -> bool:
        if super().is_const(name):
            return True
        p = self.producer.get(name)
        return p is not None and p.op_type == "DequantizeLinear" and super().is_const(p.input[0])

    def const(self, name: str):
        if not name or not self.is_const(name):
            return None
        if super().is_const(name):
            return super().const(name)
        p = self.producer[name]
        q = super().const(p.input[0]).astype(np.float64)
        scale = super().const(p.input[1]) if len(p.input) > 1 else np.float64(1)
        zp = super().const(p.input[2]) if len(p.input) > 2 and p.input[2] else 0
        return ((q - np.asarray(zp, np.float64)) * np.asarray(scale, np.float64)).astype(np.float32)


def _pow2_pos(scale: np.ndarray | None) -> int | None:
    if scale is None or scale.size != 1:
        return None
    s = float(scale.reshape(()))
    if not s > 0 or not math.isfinite(s):
        return None
    m, e = math.frexp(s)
    if m != 0.5:
        return None
    return -(e - 1)


class _Graph(GraphContext):
    """The lowering's lookups: lsc.ir's GraphContext (one lookup class for every stage) under
    the short names the lowering uses, plus Q/DQ position parsing."""

    def __init__(self, model: onnx.ModelProto):
        super().__init__(model)
        self.g = model.graph
        self.inits = self._inits
        self.prod = self.producer
        self.cons = self.consumers
        self.outputs = self.graph_outputs

    def qparams(self, node: onnx.NodeProto) -> int | None:
        """Position of a Q/DQ node if its scale is a scalar power of two and zero point 0."""
        pos = _pow2_pos(self.const(node.input[1]) if len(node.input) > 1 else None)
        if pos is None:
            return None
        if len(node.input) > 2 and node.input[2]:
            zp = self.const(node.input[2])
            if zp is None or zp.size != 1 or int(zp.reshape(())) != 0:
                return None
        return pos


def _hwc(shape, name, ranks: tuple[int, ...]) -> tuple[int, int, int]:
    """(H, W, C) of a batch-1 tensor as the DPU stores it: [1, C, H, W] as H·W pixels of C
    bytes; with rank 3 / 2 allowed, [1, C, L] as 1 x L and [1, C] as 1 x 1."""
    if shape is None or len(shape) not in ranks or any(d is None for d in shape):
        raise _Skip(f"tensor {name!r} is not a static rank-{'/'.join(map(str, ranks))} tensor", "feature_maps.ranks")
    if shape[0] != 1:
        raise _Skip(f"tensor {name!r} has batch {shape[0]}, the DPU lowering needs batch 1", "feature_maps.batch")
    dims = tuple(int(d) for d in shape[1:]) + (1,) * (4 - len(shape))
    c, h, w = dims if len(shape) == 4 else (dims[0], 1, dims[1])
    return h, w, c


class _Lowerer:
    def __init__(self, model: onnx.ModelProto, data: dict, partition: PartitionResult | None = None):
        model = onnx.shape_inference.infer_shapes(model)
        topological_sort(model.graph)
        seen: set[str] = set()
        for i, node in enumerate(model.graph.node):       # unique node names (layers are keyed by them)
            name = node.name or f"{node.op_type}_{i}"
            while name in seen:
                name = f"{name}_{i}"
            node.name = name
            seen.add(name)
        self.G = _Graph(model)
        self.data = data
        self.ctx = QdqContext(model, self.G.shapes)
        self.on_dpu = partition.nodes_on(Device.DPU) if partition is not None else None
        self.known = set(partition.node_device) if partition is not None else set()
        # without a partition the Q/DQ model's own 4-D tensors are the DPU tensors (as before);
        # with one, every rank the target's feature maps allow
        self.ranks = tuple(data["feature_maps"]["ranks"]) if partition is not None else (4,)
        self.tensors: dict[str, TensorInfo] = {}
        self.dq_src: dict[str, str] = {}     # act DQ output → dpu tensor
        self.fallbacks: list[dict] = []
        self.layer_of_q: dict[str, Layer] = {}

    # ------------------------------------------------------------------ classification
    def classify(self) -> None:
        G = self.G
        for node in G.g.node:
            if node.op_type == "QuantizeLinear":
                pos = G.qparams(node)
                shape = G.shapes.get(node.output[0])
                if pos is None or G.dtypes.get(node.output[0], 3) != onnx.TensorProto.INT8:
                    continue
                try:
                    h, w, c = _hwc(shape, node.output[0], self.ranks)
                except _Skip:
                    continue
                self.tensors[node.output[0]] = TensorInfo(node.output[0], h, w, c, pos)
        for node in G.g.node:
            if node.op_type == "DequantizeLinear" and node.input[0] in self.tensors:
                if G.qparams(node) == self.tensors[node.input[0]].pos:
                    self.dq_src[node.output[0]] = node.input[0]

    def act_input(self, name: str) -> str:
        if name not in self.dq_src:
            raise _Skip(f"input {name!r} is not a dequantized DPU tensor", "quantization")
        return self.dq_src[name]

    def const_dq(self, name: str, dtype) -> tuple[np.ndarray, int]:
        node = self.G.prod.get(name)
        if node is None or node.op_type != "DequantizeLinear":
            raise _Skip(f"{name!r} is not a DequantizeLinear of a constant", "quantization")
        q = self.G.const(node.input[0])
        pos = self.G.qparams(node)
        if q is None or pos is None or q.dtype != dtype:
            raise _Skip(f"{name!r}: constant must be {np.dtype(dtype).name} with a power-of-two scale",
                        "quantization")
        return q, pos

    # ------------------------------------------------------------------ matching
    def match_layers(self) -> None:
        G = self.G
        for q in G.g.node:
            if q.op_type != "QuantizeLinear" or q.output[0] not in self.tensors:
                continue
            src = G.prod.get(q.input[0])
            if src is None or src.op_type == "Constant":
                continue
            if src.op_type == "DequantizeLinear":
                raise LscInputError(f"QuantizeLinear {q.name!r} re-quantizes a DequantizeLinear output; "
                                    f"the contract has one Q/DQ pair per tensor")
            layer = self.match_one(q, src)
            if layer is not None:
                self.layer_of_q[q.output[0]] = layer
        if self.on_dpu is not None:
            self.check_covered()

    def match_one(self, q: onnx.NodeProto, src: onnx.NodeProto) -> Layer | None:
        """The layer writing ``q``'s DPU tensor, or None where ``q`` is an entry."""
        grp = self.group(q, src)
        if self.on_dpu is not None and not self.wanted(grp):
            return None
        if self.on_dpu is None:
            fail = self.illegal(grp)
            if fail is not None:
                if grp.main.op_type in _DPU_LIKE or grp.label:
                    self.fallbacks.append({"node": grp.main.name, "op_type": grp.label or grp.main.op_type,
                                           "reason": fail.reason})
                return None
        try:
            return self.build(q, grp)
        except _Skip as exc:
            if self.on_dpu is not None:
                raise LscInternalError(
                    f"lowering: node {grp.main.name!r} ({grp.main.op_type}) is on the DPU in the partition "
                    f"but cannot be lowered: {exc} (rule {exc.rule})") from exc
            if grp.main.op_type in _DPU_LIKE or grp.label:
                self.fallbacks.append({"node": grp.main.name, "op_type": grp.label or grp.main.op_type,
                                       "reason": str(exc)})
            return None

    def group(self, q: onnx.NodeProto, src: onnx.NodeProto) -> "_Group":
        """Which nodes one layer covers: a spelled pool / hard activation, a tie-break Add, an
        op with its fused activation (Conv/ConvTranspose/Add + activation) or an op alone."""
        G = self.G
        gp = hard_act.match_gap(q.input[0], G.prod, G.const)
        if gp is not None:
            return _Group(gp.nodes[0], gap=gp, label="spelled GlobalAveragePool")
        sp = hard_act.match(q.input[0], G.prod, G.const)
        if sp is not None:
            inner = G.prod.get(sp.source)
            main = inner if inner is not None and inner.op_type in ("Conv", "ConvTranspose") \
                and sp.source not in self.dq_src else sp.nodes[0]
            return _Group(main, spelled=sp, label=f"spelled {sp.kind}")
        tie = self.tie_break(src)
        if tie is not None:
            src = tie
        if src.op_type in ACTIVATION_OPS:
            inner = G.prod.get(src.input[0])
            if inner is not None and inner.op_type in ("Conv", "ConvTranspose", "Add") \
                    and self._single_use(inner.output[0]):
                return _Group(inner, act=src, tie=tie and G.prod[q.input[0]])
        return _Group(src, tie=tie and G.prod[q.input[0]])

    def wanted(self, grp: "_Group") -> bool:
        """Partition mode: the group's op is on the DPU, or a node the quantizer made (a spelled
        chain) for a layer the partition put there."""
        name = grp.main.name
        return name in self.on_dpu or name not in self.known

    def illegal(self, grp: "_Group") -> Support | None:
        """No partition: the target rule table's verdict on the group's op and fused activation."""
        if grp.gap is not None or (grp.spelled is not None and grp.main is grp.spelled.nodes[0]):
            return None
        main, data = grp.main, self.rule_data(grp.main)
        sup = cap.check_node(main, self.ctx, data, standalone=False)
        if not sup.ok:
            return sup
        act = grp.act
        if act is None and grp.spelled is not None:
            return None
        if act is not None:
            kind, fail = cap.activation_kind(act, self.ctx, data)
            if fail is not None:
                return fail
            fuse = cap.check_fusion(act, kind, main, sup.engine, data)
            return None if fuse.ok else fuse
        return None

    def rule_data(self, node: onnx.NodeProto) -> dict:
        """The target data; for a product of two DPU tensors (no partition: the Q/DQ model
        asks for it) the eltwise engine widened to what ELEW computes (add, mul, a per-channel
        multiplier), since a data file that models it lists Mul in engines.eltwise.ops."""
        if node.op_type != "Mul" or any(self.ctx.is_const(i) for i in node.input):
            return self.data
        data = copy.deepcopy(self.data)
        elt = data["engines"].setdefault("eltwise", {"ops": [], "fused_activations": []})
        elt["ops"] = sorted(set(elt.get("ops", [])) | {"Mul"})
        elt["broadcast"] = True
        return data

    def check_covered(self) -> None:
        """Partition mode: every DPU node of the partition is part of a layer."""
        covered = {n for la in self.layer_of_q.values() for n in la.nodes}
        for node in self.G.g.node:
            if node.name in self.on_dpu and node.name not in covered:
                raise LscInternalError(
                    f"lowering: node {node.name!r} ({node.op_type}) is on the DPU in the partition but no "
                    f"DPU layer covers it (its output is not a DPU tensor read by DPU layers)")

    def _single_use(self, name: str) -> bool:
        return len(self.G.cons.get(name, [])) == 1 and name not in self.G.outputs

    def _sole_reader(self, q: onnx.NodeProto) -> None:
        if len(self.G.cons.get(q.input[0], [])) != 1 or q.input[0] in self.G.outputs:
            raise _Skip(f"float output {q.input[0]!r} feeds more than its QuantizeLinear", "quantization")

    def build(self, q: onnx.NodeProto, grp: "_Group") -> Layer:
        out = self.tensors[q.output[0]]
        if grp.gap is not None:
            return self.spelled_gap(q, grp.gap, out)
        if grp.spelled is not None:
            return self.spelled(q, grp.spelled, out)
        self._sole_reader(q)
        main = grp.main
        act = self.act_code(grp.act) if grp.act is not None else Act.NONE
        layer = self.build_op(main, q, out, act)
        nodes = (main.name,) + ((grp.act.name,) if grp.act is not None else ())
        layer = layer.with_(nodes=nodes)
        if grp.tie is not None:
            layer = self.check_tie_break(grp.tie, layer)
            layer = layer.with_(nodes=nodes + (grp.tie.name,))
        return layer

    def build_op(self, main: onnx.NodeProto, q: onnx.NodeProto, out: TensorInfo, act: Act) -> Layer:
        kind = main.op_type
        if kind in ("Conv", "ConvTranspose"):
            return self.conv(main, out, act)
        if kind in ("Add", "Mul"):
            return self.elew(main, out, act)
        if kind in ("MaxPool", "AveragePool", "GlobalAveragePool"):
            return self.pool(main, out)
        if kind == "Resize":
            return self.resize(main, out)
        if kind == "Concat":
            return self.concat(main, out)
        if kind in ("Split", "Slice"):
            return self.channel_slice(main, q.input[0], out)
        if kind in ("Reshape", "Flatten", "Identity"):
            return self.reshape(main, out)
        if kind == "Pad":
            return self.pad(main, out)
        if kind in ACTIVATION_OPS:
            return self.standalone_act(main, out)
        raise _Skip(f"{kind} has no DPU lowering", "ops")

    def spelled(self, q: onnx.NodeProto, sp: hard_act.Spelled, out: TensorInfo) -> Layer:
        """Conv / ConvTranspose (or a dequantized DPU tensor) → the spelled DPU hard-swish /
        hard-sigmoid chain (hard_act) → Q: one layer with act 4 / 5 that always uses the DPU's
        arithmetic and rounding (rnd 0), since that is what the reference computes."""
        G = self.G
        self._sole_reader(q)
        if sp.o != out.pos:
            raise _Skip(f"spelled {sp.kind} rounds to position {sp.o}, its QuantizeLinear to {out.pos}",
                        "quantization")
        inner = G.prod.get(sp.source)
        act = Act.HARDSWISH if sp.kind == "hardswish" else Act.HARDSIGMOID
        if sp.source in self.dq_src:
            x = self.tensors[self.dq_src[sp.source]]
            layer = self.standalone_act(sp.nodes[0], out, act=act, src=x)
            cut, main_names = layer.shift_cut, ()
        elif inner is not None and inner.op_type in ("Conv", "ConvTranspose") and self._single_use(sp.source):
            layer = self.conv(inner, out, act)
            cut, main_names = layer.cut, (inner.name,)
        else:
            raise _Skip(f"spelled {sp.kind} after {inner.op_type if inner is not None else 'a graph input'}, "
                        f"not a conv or a dequantized DPU tensor", "quantization")
        if sp.g != min(kernels.HS_GUARD, cut):
            raise _Skip(f"spelled {sp.kind} keeps {sp.g} guard bits, the layer's rounding shift {cut} gives "
                        f"{min(kernels.HS_GUARD, cut)}", "quantization")
        return layer.with_(tie_break=True, spelled=True, nodes=main_names + tuple(n.name for n in sp.nodes))

    def spelled_gap(self, q: onnx.NodeProto, gp: hard_act.SpelledPool, out: TensorInfo) -> Layer:
        """ReduceSum → … → Q spelling the DPU's global average pool (hard_act.spell_gap): POOL avg
        with the model's multiplier, found as the smallest shift that makes
        ``factor · 2^(shift − ipos)`` an integer below 2^16; rnd 0 always."""
        self._sole_reader(q)
        x = self.tensors[self.act_input(gp.source)]
        if gp.o != out.pos or (out.h, out.w, out.c) != (1, 1, x.c):
            raise _Skip("spelled global average pool does not match its QuantizeLinear's position or shape",
                        "quantization")
        for shift in range(0, 64):
            m = gp.factor * 2.0 ** (shift - x.pos)
            if m >= 1 << 16:
                break
            if m == int(m) and m >= 1:
                return PoolLayer(name=gp.nodes[0].name, inputs=(x.name,), output=out.name, mode=1, kh=x.h,
                                 kw=x.w, sh=1, sw=1, pads=(0, 0, 0, 0), mult=int(m), shift=shift,
                                 tie_break=True, spelled=True, nodes=tuple(n.name for n in gp.nodes))
        raise _Skip(f"spelled global average pool factor {gp.factor!r} is no 16-bit multiplier", "quantization")

    def tie_break(self, node: onnx.NodeProto) -> onnx.NodeProto | None:
        """If ``node`` is ``Add(v, δ)`` with δ a float32 scalar initializer / Constant and ``v``
        produced by an Add / Mul / AveragePool / GlobalAveragePool (optionally through Relu) read only
        here, return v's producer: the quantizer's tie-break (see check_tie_break)."""
        if node.op_type != "Add" or len(node.input) != 2:
            return None
        for k in (0, 1):
            c = self.G.const(node.input[k])
            if c is None or c.dtype != np.float32 or c.size != 1 or node.input[k] in self.dq_src:
                continue
            inner = self.G.prod.get(node.input[1 - k])
            if inner is None or not self._single_use(inner.output[0]):
                return None
            core = inner
            if core.op_type == "Relu":
                core = self.G.prod.get(core.input[0])
            if core is not None and core.op_type in ("Add", "Mul", "AveragePool", "GlobalAveragePool"):
                return inner
            return None
        return None

    def check_tie_break(self, node: onnx.NodeProto, layer: Layer) -> Layer:
        """``Add(v, δ)`` before the QuantizeLinear with δ = 2^-(P+1), P the position of the exact
        value ``v`` the layer rounds (eltwise add: the common input position; eltwise mul: the
        sum of the input positions; average pool with a power-of-two window n: ipos + log2 n). For any v on the 2^-P grid, QuantizeLinear's
        half-to-even rounding of v + δ equals DPU_ROUND (half toward +inf) of v, so the reference
        computes the DPU's rounding exactly; the layer then always uses rnd = 0."""
        k = 0 if self.G.const(node.input[0]) is not None else 1
        delta = float(self.G.const(node.input[k]).reshape(()))
        opos = self.tensors[layer.output].pos
        if isinstance(layer, ElewLayer):
            P = layer.shift_out + opos
        elif isinstance(layer, PoolLayer) and layer.mode == 1:
            n = layer.kh * layer.kw
            if n & (n - 1):
                raise _Skip(f"tie-break Add after an average pool of {n} (not a power of two) values",
                            "quantization")
            P = self.tensors[layer.inputs[0]].pos + n.bit_length() - 1
            if layer.mult * 2.0 ** (P - opos) != 2.0 ** layer.shift:
                raise _Skip("average pool multiplier is not exact", "quantization")
        else:
            raise _Skip("tie-break Add after a layer that is not an eltwise op or an average pool", "quantization")
        if P - opos < 1:
            raise _Skip("tie-break Add on a layer that does not round (output not coarser than its value)",
                        "quantization")
        if delta != 2.0 ** -(P + 1):
            raise _Skip(f"Add of {delta!r} before the QuantizeLinear is not the tie-break 2^-{P + 1}", "quantization")
        return layer.with_(tie_break=True)

    def act_code(self, node: onnx.NodeProto) -> Act:
        """The activation's code, from the rule table's reading of it (capability.activation_kind)."""
        kind, fail = cap.activation_kind(node, self.ctx, self.data)
        if fail is not None or kind is None:
            raise _Skip(fail.reason if fail else f"{node.op_type} is no DPU activation",
                        fail.rule if fail else "ops")
        return Act.of_kind(kind)

    def op(self, node: onnx.NodeProto) -> cap.Op:
        return cap.Op(node, self.ctx, self.data)

    def conv(self, node, out: TensorInfo, act: Act) -> Layer:
        x = self.tensors[self.act_input(node.input[0])]
        w, wpos = self.const_dq(node.input[1], np.int8)
        if len(node.input) > 2 and node.input[2]:
            b, bpos = self.const_dq(node.input[2], np.int32)
        else:
            b, bpos = np.zeros(out.c, np.int32), x.pos + wpos
        op = self.op(node)
        pt, pl, pb, pr = op.pads()
        sh, sw = op.strides()
        kh, kw = int(w.shape[2]), int(w.shape[3])
        f = dict(name=node.name, inputs=(x.name,), output=out.name, kh=kh, kw=kw, sh=sh, sw=sw,
                 pads=(pt, pb, pl, pr), shift_cut=x.pos + wpos - out.pos, shift_bias=x.pos + wpos - bpos,
                 act=act, act_pos=out.pos, bias=b.astype(np.int32))
        self.check_conv_shifts(f["shift_cut"], f["shift_bias"], act, out.pos)
        if node.op_type == "ConvTranspose":
            if (out.h, out.w, out.c) != (x.h * sh, x.w * sw, w.shape[1]):
                raise _Skip("ConvTranspose output shape mismatch", "shapes")
            return DeconvLayer(**f, weights=np.ascontiguousarray(w.transpose(1, 2, 3, 0)))
        if int(attr(node, "group", 1)) == 1:
            return ConvLayer(**f, weights=np.ascontiguousarray(w.transpose(0, 2, 3, 1)))
        if x.c == out.c and w.shape[1] == 1:
            return DwConvLayer(**f, weights=np.ascontiguousarray(w[:, 0]))
        raise _Skip(f"grouped conv with group {attr(node, 'group', 1)}", "conv.groups")

    @staticmethod
    def check_conv_shifts(shift_cut: int, shift_bias: int, act: Act, opos: int) -> None:
        """The CONV shift fields and the activation table's position rules (docs/isa.md): the
        quantizer's positions decide them, the partitioner cannot see them."""
        if not 0 <= shift_cut <= 63:
            raise _Skip(f"shift_cut {shift_cut} outside [0, 63]", "quantization.shift_cut")
        if not min(0, shift_cut - 16) <= shift_bias <= 15:
            raise _Skip(f"shift_bias {shift_bias} outside [min(0, shift_cut - 16), 15]", "quantization.shift_bias")
        cut = shift_cut - min(shift_bias, 0)
        rule = position_rules.RULES.get(act)
        if rule is not None and not rule.admits(opos, cut + opos):
            raise _Skip(f"{position_rules.describe(act)}, got {opos} and {cut + opos}",
                        "quantization.act_pos")

    def standalone_act(self, node, out: TensorInfo, act: Act | None = None, src: TensorInfo | None = None) -> Layer:
        """A standalone activation on the ALU (ACT): the input shifted left by ``shift_in`` so the
        rounding shift ``shift_cut = ipos + shift_in − opos`` is >= 0 (plus the hard-swish guard
        bits where they fit the 5-bit shift)."""
        x = src if src is not None else self.tensors[self.act_input(node.input[0])]
        act = self.act_code(node) if act is None else act
        if (x.h, x.w, x.c) != (out.h, out.w, out.c):
            raise _Skip("activation output shape differs from its input's", "shapes")
        shift_in = max(0, out.pos - x.pos)
        if act.is_hard:
            shift_in = min(31, shift_in + kernels.HS_GUARD)
        rule = position_rules.RULES.get(act)
        if rule is not None and rule.acc[0] is not None:
            shift_in = max(shift_in, rule.acc[0] - x.pos)     # the smallest accumulator it admits
        if rule is not None and rule.in_shift_max is not None and out.pos - x.pos > rule.in_shift_max:
            raise _Skip(f"{act.label} output position {out.pos} more than {rule.in_shift_max} above its "
                        f"input's {x.pos}", "quantization.shift_in")
        if shift_in > position_rules.SHIFT_IN_MAX:
            raise _Skip(f"activation input shift {shift_in} above 31 (input position {x.pos}, output "
                        f"position {out.pos})", "quantization.shift_in")
        cut = x.pos + shift_in - out.pos
        if rule is not None and not rule.admits(out.pos, x.pos + shift_in):
            raise _Skip(f"{position_rules.describe(act)}, got {out.pos} and {x.pos + shift_in}",
                        "quantization.act_pos")
        if cut > 63:
            raise _Skip(f"activation rounding shift {cut} above 63", "quantization.shift_cut")
        return ActLayer(name=node.name, inputs=(x.name,), output=out.name, act=act, shift_in=shift_in,
                        shift_cut=cut, act_pos=out.pos)

    def reshape(self, node, out: TensorInfo) -> Layer:
        """Reshape / Flatten / Identity that keeps the channel axis: the HWC bytes are unchanged
        (pixels flattened or split), so the output is a view of its input."""
        x = self.tensors[self.act_input(node.input[0])]
        if out.pos != x.pos:
            raise _Skip(f"{node.op_type} output position differs from its input's", "quantization")
        if x.c != out.c or x.h * x.w != out.h * out.w:
            raise _Skip(f"{node.op_type} from {x.c}x{x.h}x{x.w} to {out.c}x{out.h}x{out.w} reorders the "
                        f"HWC bytes (needs a transpose copy)", "layout.reshape_keep_channels")
        return SliceLayer(name=node.name, inputs=(x.name,), output=out.name, offset=0)

    def const_operand(self, name: str, c: int) -> tuple[np.ndarray, int] | None:
        """An int8 constant operand (scalar or per-channel: size C, every axis but the channel
        axis 1) → the ``c`` channel bytes and its position; None when ``name`` is not a
        dequantized constant."""
        node = self.G.prod.get(name)
        if node is None or node.op_type != "DequantizeLinear" or node.input[0] in self.tensors:
            return None
        q, pos = self.const_dq(name, np.int8)
        if q.size == 1:
            return np.full(c, int(q.reshape(())), np.int8), pos
        shape = tuple(int(d) for d in q.shape)
        if q.size == c and 1 <= len(shape) <= 4 and ((1,) * (4 - len(shape)) + shape)[1] == c:
            return np.ascontiguousarray(q.reshape(c)), pos
        raise _Skip(f"constant operand of shape {list(shape)} is neither scalar nor per-channel",
                    "alu.constant_operand")

    def elew(self, node, out: TensorInfo, act: Act) -> Layer:
        for k in (0, 1):
            if node.input[k] not in self.dq_src:
                cst = self.const_operand(node.input[k], out.c)
                if cst is not None:
                    return self.elew_const(node, self.tensors[self.act_input(node.input[1 - k])], cst, out, act)
        a = self.tensors[self.act_input(node.input[0])]
        b = self.tensors[self.act_input(node.input[1])]
        bcast = False
        if (a.h, a.w, a.c) != (out.h, out.w, out.c):
            a, b = b, a
        if (a.h, a.w, a.c) != (out.h, out.w, out.c):
            raise _Skip("eltwise output shape differs from both inputs", "shapes")
        if (b.h, b.w, b.c) != (a.h, a.w, a.c):
            if node.op_type == "Mul" and (b.h, b.w, b.c) == (1, 1, a.c):
                bcast = True
            else:
                raise _Skip("eltwise broadcast other than a per-channel multiplier", "eltwise.broadcast")
        f = self.elew_shifts(node.op_type, a.pos, b.pos, out.pos)
        return ElewLayer(name=node.name, inputs=(a.name, b.name), output=out.name, act=act, bcast=bcast, **f)

    def elew_const(self, node, a: TensorInfo, cst: tuple[np.ndarray, int], out: TensorInfo, act: Act) -> Layer:
        """Add / Mul of a DPU tensor and a scalar or per-channel int8 constant: ELEW with the
        constant's ``c`` bytes broadcast over pixels (loaded from PARAM)."""
        vals, bpos = cst
        if (a.h, a.w, a.c) != (out.h, out.w, out.c):
            raise _Skip("eltwise output shape differs from its input's", "shapes")
        f = self.elew_shifts(node.op_type, a.pos, bpos, out.pos)
        return ElewLayer(name=node.name, inputs=(a.name,), output=out.name, act=act, bcast=True, const=True,
                         weights=vals, **f)

    @staticmethod
    def elew_shifts(op_type: str, apos: int, bpos: int, opos: int) -> dict:
        """ELEW kind and shifts within the eltwise engine's ranges (isa.ELEW_SHIFT_IN /
        ELEW_SHIFT_OUT, docs/isa.md): quantization's."""
        if op_type == "Add":
            common = max(apos, bpos)
            f = {"op": 0, "shift_a": common - apos, "shift_b": common - bpos, "shift_out": common - opos}
            if max(f["shift_a"], f["shift_b"]) > isa.ELEW_SHIFT_IN[1]:
                raise _Skip(f"eltwise input shifts above {isa.ELEW_SHIFT_IN[1]}", "quantization.shift_in")
        else:
            f = {"op": 1, "shift_a": 0, "shift_b": 0, "shift_out": apos + bpos - opos}
        lo, hi = isa.ELEW_SHIFT_OUT
        if not lo <= f["shift_out"] <= hi:
            raise _Skip(f"eltwise output shift outside [{lo}, {hi}]", "quantization.shift_out")
        return f

    def pool(self, node, out: TensorInfo) -> Layer:
        x = self.tensors[self.act_input(node.input[0])]
        if node.op_type == "GlobalAveragePool":
            kh, kw, sh, sw, pads, mode = x.h, x.w, 1, 1, (0, 0, 0, 0), 1
        else:
            op = self.op(node)
            kh, kw = op.kernel()
            sh, sw = op.strides()
            pt, pl, pb, pr = op.pads()
            pads, mode = (pt, pb, pl, pr), 0 if node.op_type == "MaxPool" else 1
        f = dict(name=node.name, inputs=(x.name,), output=out.name, mode=mode, kh=kh, kw=kw, sh=sh, sw=sw,
                 pads=pads)
        if mode == 0:
            if out.pos != x.pos:
                raise _Skip("MaxPool output position differs from its input's", "quantization")
            return PoolLayer(**f)
        mult, shift = avg_multiplier(kh * kw, out.pos - x.pos)
        return PoolLayer(**f, mult=mult, shift=shift)

    def resize(self, node, out: TensorInfo) -> Layer:
        x = self.tensors[self.act_input(node.input[0])]
        if out.pos != x.pos:
            raise _Skip("Resize output position differs from its input's", "quantization")
        if out.h % x.h or out.w % x.w or out.c != x.c:
            raise _Skip("Resize by a non-integer factor", "layout.resize_integer_factor")
        return UpsampleLayer(name=node.name, inputs=(x.name,), output=out.name, fh=out.h // x.h, fw=out.w // x.w)

    def pad(self, node, out: TensorInfo) -> Layer:
        """Zero Pad of H and W: a copy into the padded buffer (PadLayer); int8 0 is exactly 0."""
        x = self.tensors[self.act_input(node.input[0])]
        if out.pos != x.pos:
            raise _Skip("Pad output position differs from its input's", "quantization")
        pads = self.G.const(node.input[1]).astype(np.int64).tolist()
        rank = len(pads) // 2
        axes = list(range(rank))
        if len(node.input) > 3 and node.input[3]:
            axes = [int(a) % 4 for a in self.G.const(node.input[3]).tolist()]
        full = [0] * 8
        for i, a in enumerate(axes):
            full[a], full[a + 4] = pads[i], pads[i + rank]
        t, l, b, r = full[2], full[3], full[6], full[7]
        if (out.h, out.w, out.c) != (x.h + t + b, x.w + l + r, x.c):
            raise _Skip("Pad output shape mismatch", "shapes")
        zeros = np.zeros(_pad_zero_bytes(out, (t, b, l, r)), np.int8)
        return PadLayer(name=node.name, inputs=(x.name,), output=out.name, pads=(t, b, l, r), weights=zeros)

    def channel_slice(self, node, name: str, out: TensorInfo) -> Layer:
        """Split / Slice along channels: the output is a view of the input (addressing)."""
        x = self.tensors[self.act_input(node.input[0])]
        if out.pos != x.pos or (out.h, out.w) != (x.h, x.w):
            raise _Skip(f"{node.op_type} output position or spatial size differs from its input's",
                        "quantization")
        if node.op_type == "Split":
            offs, off = {}, 0
            for o in node.output:
                offs[o] = off
                sh = self.G.shapes.get(o)
                if sh is None or len(sh) < 2 or sh[1] is None:
                    raise _Skip("Split output without a static shape", "shapes")
                off += int(sh[1])
            start = offs[name]
        else:
            start = int(self.G.const(node.input[1]).reshape(-1)[0])
            start = max(0, start + x.c) if start < 0 else min(start, x.c)
        if start + out.c > x.c:
            raise _Skip("channel slice outside its input", "shapes")
        return SliceLayer(name=node.name, inputs=(x.name,), output=out.name, offset=start)

    def concat(self, node, out: TensorInfo) -> Layer:
        ins = [self.tensors[self.act_input(n)] for n in node.input]
        if any(t.pos != out.pos or (t.h, t.w) != (out.h, out.w) for t in ins):
            raise _Skip("Concat inputs differ in position or spatial size from the output", "quantization")
        return ConcatLayer(name=node.name, inputs=tuple(t.name for t in ins), output=out.name)


@dataclass
class _Group:
    """The nodes one layer covers: ``main`` (the op the layer runs), its fused ``act``, the
    quantizer's tie-break Add ``tie``, or a spelled hard activation / global average pool."""

    main: onnx.NodeProto
    act: onnx.NodeProto | None = None
    tie: onnx.NodeProto | None = None
    spelled: hard_act.Spelled | None = None
    gap: hard_act.SpelledPool | None = None
    label: str = ""


def _pad_zero_bytes(out: "TensorInfo", pads: tuple[int, int, int, int]) -> int:
    """Zero bytes a PadLayer keeps in PARAM: one padded row's worth of pixels (at least one
    pixel), enough for any border run the tiler saves (tiling.Tiler._pad)."""
    return max(1, out.w) * out.c


_DPU_LIKE = {"Conv", "ConvTranspose", "Add", "Mul", "MaxPool", "AveragePool", "GlobalAveragePool",
             "Resize", "Concat", "Split", "Slice", "Reshape", "Flatten", *ACTIVATION_OPS}


def avg_multiplier(n: int, dpos: int) -> tuple[int, int]:
    """(mult, shift) with mult < 2^16 and mult · 2^-shift ≈ 2^dpos / n, as fine as fits."""
    target = 2.0 ** dpos / n
    best = (1, 0)
    for shift in range(0, 64):
        m = round(target * 2 ** shift)
        if m >= 1 << 16:
            break
        best = (m, shift)
    if best[0] == 0:
        raise _Skip("average pool multiplier underflows", "quantization")
    return best


def lower(model: onnx.ModelProto, partition: PartitionResult | None = None, data: dict | None = None) -> Lowered:
    """Split ``model`` into DPU layers and CPU nodes, then into ordered segments.

    With ``partition`` its DPU nodes are lowered, nothing else; one that cannot be is an
    LscInternalError naming the node and the rule. Without one the Q/DQ structure proposes
    the layers and ``data`` (a target file's dict; default the B4096 target) rules on each:
    a refused one runs on the CPU and is listed in ``fallbacks``."""
    if data is None:
        from lsc.backends.dpu.target import load_target
        data = load_target().data
    L = _Lowerer(model, data, partition)
    L.classify()
    L.match_layers()
    G = L.G
    dev: dict[int, str] = {}
    layer_node = {}
    for layer in L.layer_of_q.values():
        for n in layer.nodes:
            layer_node[n] = layer
    for i, node in enumerate(G.g.node):
        d = "CPU"
        if node.op_type == "QuantizeLinear" and node.output[0] in L.tensors:
            d = "DPU"
        elif node.op_type == "DequantizeLinear" and node.output[0] in L.dq_src:
            d = "DPU"
        elif node.name in layer_node:
            d = "DPU"
        dev[i] = d
    # constant DQs (weights/bias) and Constants go with their consumers' device
    idx = {id(n): i for i, n in enumerate(G.g.node)}
    for i, node in enumerate(G.g.node):
        if node.op_type in ("DequantizeLinear", "Constant") and node.output[0] not in L.dq_src:
            users = G.cons.get(node.output[0], [])
            if users and all(dev[idx[id(u)]] == "DPU" for u in users) and \
                    all(u.name in layer_node for u in users):
                dev[i] = "DPU"
    groups = _group(G, dev, idx)
    while True:                     # a DPU segment without a layer (only Q/DQ) runs on the CPU instead
        empty = [members for (lv, d), members in groups.items()
                 if d == 0 and not any(G.g.node[i].name in layer_node for i in members)]
        if not empty:
            break
        for members in empty:
            for i in members:
                dev[i] = "CPU"
                node = G.g.node[i]
                if node.op_type == "QuantizeLinear":
                    L.tensors.pop(node.output[0], None)
                elif node.op_type == "DequantizeLinear":
                    L.dq_src.pop(node.output[0], None)
        groups = _group(G, dev, idx)
    segments = []
    for (lv, d), members in sorted(groups.items()):
        nodes = [G.g.node[i] for i in members]
        seg = Segment(len(segments), "DPU" if d == 0 else "CPU", nodes)
        segments.append(seg)
    opset = next((o.version for o in G.model.opset_import if o.domain in ("", "ai.onnx")), 17)
    seg_of = {}
    for s in segments:
        for n in s.nodes:
            for o in n.output:
                seg_of[o] = s.index
    for s in segments:
        if s.device == "DPU":
            _fill_dpu(s, L, seg_of)
        else:
            _fill_cpu(s, G, seg_of, opset)
    gi = [{"name": v.name, "shape": list(G.shapes.get(v.name, ())), "dtype": int(G.dtypes.get(v.name, 1))}
          for v in G.g.input if v.name not in G.inits]
    go = [{"name": v.name, "shape": list(G.shapes.get(v.name, ()) or ()), "dtype": int(G.dtypes.get(v.name, 1))}
          for v in G.g.output]
    exit_shapes = {n: [int(d) for d in G.shapes[n]] for s in segments for _, n in s.exits
                   if G.shapes.get(n) is not None and len(G.shapes[n]) != 4}
    return Lowered(L.tensors, segments, L.fallbacks, gi, go, opset, exit_shapes)


def _group(G: _Graph, dev: dict[int, str], idx: dict[int, int]) -> dict[tuple[int, int], list[int]]:
    """(level, 0 DPU | 1 CPU) → node indices; level = max over producers of theirs, +1 across devices."""
    level: dict[int, int] = {}
    for i, node in enumerate(G.g.node):
        lv = 0
        for inp in node.input:
            p = G.prod.get(inp)
            if p is None:
                continue
            j = idx[id(p)]
            lv = max(lv, level[j] + (dev[j] != dev[i]))
        level[i] = lv
    groups: dict[tuple[int, int], list[int]] = {}
    for i in range(len(G.g.node)):
        groups.setdefault((level[i], 0 if dev[i] == "DPU" else 1), []).append(i)
    return groups


def _fill_dpu(s: Segment, L: _Lowerer, seg_of: dict) -> None:
    G = L.G
    layer_nodes = {n for la in L.layer_of_q.values() for n in la.nodes}
    for node in s.nodes:
        if node.op_type == "QuantizeLinear":
            t = node.output[0]
            if t in L.layer_of_q:
                s.layers.append(L.layer_of_q[t])
            else:
                s.entries.append((node.input[0], t))
            if t in G.outputs or any(u.op_type != "DequantizeLinear" or u.output[0] not in L.dq_src
                                     for u in G.cons.get(t, [])):
                s.exits.append((t, t))
        elif node.op_type == "DequantizeLinear" and node.output[0] in L.dq_src:
            out = node.output[0]
            if out in G.outputs or any(u.name not in layer_nodes for u in G.cons.get(out, [])):
                s.exits.append((L.dq_src[out], out))


def _fill_cpu(s: Segment, G: _Graph, seg_of: dict, opset: int) -> None:
    produced = {o for n in s.nodes for o in n.output if o}
    needed_inits, inputs, seen = [], [], set()
    for n in s.nodes:
        for inp in n.input:
            if not inp or inp in produced or inp in seen:
                continue
            seen.add(inp)
            if inp in G.inits:
                needed_inits.append(G.inits[inp])
            else:
                inputs.append(inp)
    outputs = []
    for n in s.nodes:
        for o in n.output:
            if not o:
                continue
            if o in G.outputs or any(seg_of.get(u.output[0]) != s.index for u in G.cons.get(o, [])):
                outputs.append(o)
    s.inputs, s.outputs = inputs, outputs

    def vi(name):
        shape = G.shapes.get(name)
        dims = None if shape is None else [d if d is not None else None for d in shape]
        return helper.make_tensor_value_info(name, G.dtypes.get(name, onnx.TensorProto.FLOAT), dims)

    graph = helper.make_graph(list(s.nodes), f"cpu_segment_{s.index}", [vi(n) for n in inputs],
                              [vi(n) for n in outputs], needed_inits)
    m = helper.make_model(graph, opset_imports=list(G.model.opset_import))
    m.ir_version = G.model.ir_version
    s.model = m
