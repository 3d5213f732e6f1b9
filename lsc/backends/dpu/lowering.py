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

import math
from dataclasses import dataclass, field

import numpy as np
import onnx
from onnx import helper, numpy_helper

from lsc.backends.dpu import hard_act, kernels
from lsc.errors import LscInputError
from lsc.ir.graph import attr, constant_node_value, consumers, graph_output_names, initializer_map, producers, \
    topological_sort, value_dtypes, value_shapes

ACT_CODES = {"none": 0, "relu": 1, "relu6": 2, "leaky": 3, "hardswish": 4, "hardsigmoid": 5}
ACT_OF_CODE = {v: k for k, v in ACT_CODES.items()}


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
class Layer:
    """One DPU operation; ``kind`` in conv/dwconv/deconv/pool/elew/upsample/concat."""

    name: str
    kind: str
    inputs: list[str]
    output: str
    p: dict = field(default_factory=dict)
    weights: np.ndarray | None = None    # int8, bank layout
    bias: np.ndarray | None = None       # int32
    nodes: list[str] = field(default_factory=list)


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


class _Skip(Exception):
    """A node that looks like a DPU op but cannot be lowered (message = the reason); ``node`` /
    ``op_type`` name what to report when it is not the QuantizeLinear's producer."""

    def __init__(self, msg: str, node: str | None = None, op_type: str | None = None):
        super().__init__(msg)
        self.node, self.op_type = node, op_type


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


class _Graph:
    def __init__(self, model: onnx.ModelProto):
        self.model = model
        self.g = model.graph
        self.inits = initializer_map(self.g)
        self.prod = producers(self.g)
        self.cons = consumers(self.g)
        self.shapes = value_shapes(model)
        self.dtypes = value_dtypes(model)
        self.outputs = graph_output_names(self.g)

    def const(self, name: str) -> np.ndarray | None:
        if name in self.inits:
            return numpy_helper.to_array(self.inits[name])
        node = self.prod.get(name)
        if node is not None and node.op_type == "Constant":
            return constant_node_value(node)
        return None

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


def _nchw(shape, name) -> tuple[int, int, int]:
    if shape is None or len(shape) != 4 or any(d is None for d in shape):
        raise _Skip(f"tensor {name!r} is not a static 4-D NCHW tensor")
    if shape[0] != 1:
        raise _Skip(f"tensor {name!r} has batch {shape[0]}, the DPU lowering needs batch 1")
    return int(shape[2]), int(shape[3]), int(shape[1])


class _Lowerer:
    def __init__(self, model: onnx.ModelProto):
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
                    h, w, c = _nchw(shape, node.output[0])
                except _Skip:
                    continue
                self.tensors[node.output[0]] = TensorInfo(node.output[0], h, w, c, pos)
        for node in G.g.node:
            if node.op_type == "DequantizeLinear" and node.input[0] in self.tensors:
                if G.qparams(node) == self.tensors[node.input[0]].pos:
                    self.dq_src[node.output[0]] = node.input[0]

    def act_input(self, name: str) -> str:
        if name not in self.dq_src:
            raise _Skip(f"input {name!r} is not a dequantized DPU tensor")
        return self.dq_src[name]

    def const_dq(self, name: str, dtype) -> tuple[np.ndarray, int]:
        node = self.G.prod.get(name)
        if node is None or node.op_type != "DequantizeLinear":
            raise _Skip(f"{name!r} is not a DequantizeLinear of a constant")
        q = self.G.const(node.input[0])
        pos = self.G.qparams(node)
        if q is None or pos is None or q.dtype != dtype:
            raise _Skip(f"{name!r}: constant must be {np.dtype(dtype).name} with a power-of-two scale")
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
            try:
                layer = self.match(q, src)
            except _Skip as exc:
                if src.op_type in _DPU_LIKE or exc.node is not None:
                    self.fallbacks.append({"node": exc.node or src.name, "op_type": exc.op_type or src.op_type,
                                           "reason": str(exc)})
                continue
            self.layer_of_q[q.output[0]] = layer

    def _single_use(self, name: str) -> bool:
        return len(self.G.cons.get(name, [])) == 1 and name not in self.G.outputs

    def match(self, q: onnx.NodeProto, src: onnx.NodeProto) -> Layer:
        G = self.G
        out = self.tensors[q.output[0]]
        act, act_nodes = "none", []
        gp = hard_act.match_gap(q.input[0], G.prod, G.const)
        if gp is not None:
            try:
                return self.spelled_gap(q, gp, out)
            except _Skip as exc:
                raise _Skip(str(exc), gp.nodes[0].name, "spelled GlobalAveragePool") from exc
        sp = hard_act.match(q.input[0], G.prod, G.const)
        if sp is not None:
            try:
                return self.spelled(q, sp, out)
            except _Skip as exc:
                raise _Skip(str(exc), sp.nodes[0].name, f"spelled {sp.kind}") from exc
        tie = self.tie_break(src)
        if tie is not None:
            tie_node, src = src, tie
        main = src
        if src.op_type in ("Relu", "Clip", "LeakyRelu", "HardSwish", "HardSigmoid"):
            inner = G.prod.get(src.input[0])
            if inner is not None and inner.op_type in ("Conv", "ConvTranspose", "Add") \
                    and self._single_use(inner.output[0]):
                act = self.act_kind(src)
                if inner.op_type == "Add" and act != "relu":
                    raise _Skip("eltwise add fuses ReLU only")
                main, act_nodes = inner, [src]
            elif src.input[0] in self.dq_src:
                main = src
            else:
                raise _Skip(f"standalone {src.op_type} reads {src.input[0]!r}, not a dequantized DPU tensor")
        if len(G.cons.get(q.input[0], [])) != 1 or q.input[0] in G.outputs:
            raise _Skip(f"float output {q.input[0]!r} feeds more than its QuantizeLinear")
        kind = main.op_type
        names = [main.name] + [n.name for n in act_nodes]
        if kind in ("Conv", "ConvTranspose"):
            layer = self.conv(main, out, act)
        elif kind in ("Add", "Mul"):
            layer = self.elew(main, out, act)
        elif kind in ("MaxPool", "AveragePool", "GlobalAveragePool"):
            layer = self.pool(main, out)
        elif kind == "Resize":
            layer = self.resize(main, out)
        elif kind == "Concat":
            layer = self.concat(main, out)
        elif kind in ("Split", "Slice"):
            layer = self.channel_slice(main, q.input[0], out)
        elif kind in ("Reshape", "Flatten"):
            layer = self.reshape(main, out)
        elif kind in _ACT_OPS:
            layer = self.standalone_act(main, out)
        else:
            raise _Skip(f"{kind} has no DPU lowering")
        layer.nodes = names
        if tie is not None:
            self.check_tie_break(tie_node, layer)
            layer.nodes = names + [tie_node.name]
        return layer

    def spelled(self, q: onnx.NodeProto, sp: hard_act.Spelled, out: TensorInfo) -> Layer:
        """Conv / ConvTranspose (or a dequantized DPU tensor) → the spelled DPU hard-swish /
        hard-sigmoid chain (hard_act) → Q: one layer with act 4 / 5 that always uses the DPU's
        arithmetic and rounding (rnd 0), since that is what the reference computes."""
        G = self.G
        if len(G.cons.get(q.input[0], [])) != 1 or q.input[0] in G.outputs:
            raise _Skip(f"float output {q.input[0]!r} feeds more than its QuantizeLinear")
        if sp.o != out.pos:
            raise _Skip(f"spelled {sp.kind} rounds to position {sp.o}, its QuantizeLinear to {out.pos}")
        inner = G.prod.get(sp.source)
        if sp.source in self.dq_src:
            x = self.tensors[self.dq_src[sp.source]]
            layer = self.standalone_act(sp.nodes[0], out, act=sp.kind, src=x)
            cut, main_names = layer.p["shift_cut"], []
        elif inner is not None and inner.op_type in ("Conv", "ConvTranspose") and self._single_use(sp.source):
            layer = self.conv(inner, out, sp.kind)
            cut, main_names = layer.p["shift_cut"] - min(layer.p["shift_bias"], 0), [inner.name]
        else:
            raise _Skip(f"spelled {sp.kind} after {inner.op_type if inner is not None else 'a graph input'}, "
                        f"not a conv or a dequantized DPU tensor")
        if sp.g != min(kernels.HS_GUARD, cut):
            raise _Skip(f"spelled {sp.kind} keeps {sp.g} guard bits, the layer's rounding shift {cut} gives "
                        f"{min(kernels.HS_GUARD, cut)}")
        layer.p["tie_break"] = layer.p["spelled"] = True
        layer.nodes = main_names + [n.name for n in sp.nodes]
        return layer

    def spelled_gap(self, q: onnx.NodeProto, gp: hard_act.SpelledPool, out: TensorInfo) -> Layer:
        """ReduceSum → … → Q spelling the DPU's global average pool (hard_act.spell_gap): POOL avg
        with the model's multiplier, found as the smallest shift that makes
        ``factor · 2^(shift − ipos)`` an integer below 2^16; rnd 0 always."""
        if len(self.G.cons.get(q.input[0], [])) != 1 or q.input[0] in self.G.outputs:
            raise _Skip(f"float output {q.input[0]!r} feeds more than its QuantizeLinear")
        x = self.tensors[self.act_input(gp.source)]
        if gp.o != out.pos or (out.h, out.w, out.c) != (1, 1, x.c):
            raise _Skip("spelled global average pool does not match its QuantizeLinear's position or shape")
        for shift in range(0, 64):
            m = gp.factor * 2.0 ** (shift - x.pos)
            if m >= 1 << 16:
                break
            if m == int(m) and m >= 1:
                p = {"mode": 1, "kh": x.h, "kw": x.w, "sh": 1, "sw": 1, "pads": (0, 0, 0, 0), "mult": int(m),
                     "shift": shift, "tie_break": True, "spelled": True}
                layer = Layer(gp.nodes[0].name, "pool", [x.name], out.name, p)
                layer.nodes = [n.name for n in gp.nodes]
                return layer
        raise _Skip(f"spelled global average pool factor {gp.factor!r} is no 16-bit multiplier")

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

    def check_tie_break(self, node: onnx.NodeProto, layer: Layer) -> None:
        """``Add(v, δ)`` before the QuantizeLinear with δ = 2^-(P+1), P the position of the exact
        value ``v`` the layer rounds (eltwise add: the common input position; eltwise mul: the
        sum of the input positions; average pool with a power-of-two window n: ipos + log2 n). For any v on the 2^-P grid, QuantizeLinear's
        half-to-even rounding of v + δ equals DPU_ROUND (half toward +inf) of v, so the reference
        computes the DPU's rounding exactly; the layer then always uses rnd = 0."""
        k = 0 if self.G.const(node.input[0]) is not None else 1
        delta = float(self.G.const(node.input[k]).reshape(()))
        if layer.kind == "elew":
            P = layer.p["shift_out"] + self.tensors[layer.output].pos
        elif layer.kind == "pool" and layer.p["mode"] == 1:
            n = layer.p["kh"] * layer.p["kw"]
            if n & (n - 1):
                raise _Skip(f"tie-break Add after an average pool of {n} (not a power of two) values")
            P = self.tensors[layer.inputs[0]].pos + n.bit_length() - 1
            if layer.p["mult"] * 2.0 ** (P - self.tensors[layer.output].pos) != 2.0 ** layer.p["shift"]:
                raise _Skip("average pool multiplier is not exact")
        else:
            raise _Skip("tie-break Add after a layer that is not an eltwise op or an average pool")
        if P - self.tensors[layer.output].pos < 1:
            raise _Skip("tie-break Add on a layer that does not round (output not coarser than its value)")
        if delta != 2.0 ** -(P + 1):
            raise _Skip(f"Add of {delta!r} before the QuantizeLinear is not the tie-break 2^-{P + 1}")
        layer.p["tie_break"] = True

    def act_kind(self, node: onnx.NodeProto) -> str:
        t = node.op_type
        if t == "Relu":
            return "relu"
        if t == "Clip":
            lo = self.G.const(node.input[1]) if len(node.input) > 1 and node.input[1] else None
            hi = self.G.const(node.input[2]) if len(node.input) > 2 and node.input[2] else None
            if lo is not None and hi is not None and float(lo) == 0.0 and float(hi) == 6.0:
                return "relu6"
            raise _Skip("Clip other than Clip(0, 6)")
        if t == "LeakyRelu":
            if np.float32(attr(node, "alpha", 0.01)) == np.float32(26 / 256):
                return "leaky"
            raise _Skip("LeakyRelu alpha other than 26/256")
        if t == "HardSwish":
            return "hardswish"
        a, b = np.float32(attr(node, "alpha", 0.2)), np.float32(attr(node, "beta", 0.5))
        if a == np.float32(1 / 6) and b == np.float32(0.5):
            return "hardsigmoid"
        raise _Skip("HardSigmoid other than alpha=1/6, beta=1/2")

    def conv(self, node, out: TensorInfo, act: str) -> Layer:
        G = self.G
        x = self.tensors[self.act_input(node.input[0])]
        w, wpos = self.const_dq(node.input[1], np.int8)
        if len(node.input) > 2 and node.input[2]:
            b, bpos = self.const_dq(node.input[2], np.int32)
        else:
            b, bpos = np.zeros(out.c, np.int32), x.pos + wpos
        if any(d != 1 for d in attr(node, "dilations", [1, 1])):
            raise _Skip("dilation other than 1")
        if attr(node, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
            raise _Skip("auto_pad is not lowered (pads must be explicit)")
        group = attr(node, "group", 1)
        kh, kw = int(w.shape[2]), int(w.shape[3])
        sh, sw = attr(node, "strides", [1, 1])
        pt, pl, pb, pr = attr(node, "pads", [0, 0, 0, 0])
        p = {"kh": kh, "kw": kw, "sh": sh, "sw": sw, "pads": (pt, pb, pl, pr),
             "shift_cut": x.pos + wpos - out.pos, "shift_bias": x.pos + wpos - bpos,
             "act": ACT_CODES[act], "act_pos": out.pos}
        if not 0 <= p["shift_cut"] <= 63:
            raise _Skip(f"shift_cut {p['shift_cut']} outside [0, 63]")
        if not min(0, p["shift_cut"] - 16) <= p["shift_bias"] <= 15:
            raise _Skip(f"shift_bias {p['shift_bias']} outside [min(0, shift_cut - 16), 15]")
        cut = p["shift_cut"] - min(p["shift_bias"], 0)
        if act == "relu6" and not 0 <= cut + out.pos <= 40:
            raise _Skip(f"relu6 needs an accumulator position in [0, 40], got {cut + out.pos}")
        if act in ("hardswish", "hardsigmoid") and not (0 <= out.pos + min(kernels.HS_GUARD, cut) and out.pos <= 31):
            raise _Skip(f"{act} needs output position + guard bits >= 0 and position <= 31")
        if node.op_type == "ConvTranspose":
            if group != 1 or (kh, kw) != (sh, sw) or any(attr(node, "pads", [0] * 4)) \
                    or any(attr(node, "output_padding", [0, 0])):
                raise _Skip("ConvTranspose other than kernel == stride, no padding, group 1")
            if (out.h, out.w, out.c) != (x.h * sh, x.w * sw, w.shape[1]):
                raise _Skip("ConvTranspose output shape mismatch")
            return Layer(node.name, "deconv", [x.name], out.name, p,
                         np.ascontiguousarray(w.transpose(1, 2, 3, 0)), b.astype(np.int32))
        if kh > 16 or kw > 16 or sh > 8 or sw > 8:
            raise _Skip("kernel above 16 or stride above 8")
        if max(pt, pb) >= kh or max(pl, pr) >= kw:
            raise _Skip("padding not below the kernel size")
        if group == 1:
            return Layer(node.name, "conv", [x.name], out.name, p,
                         np.ascontiguousarray(w.transpose(0, 2, 3, 1)), b.astype(np.int32))
        if group == x.c == out.c and w.shape[1] == 1:
            if act not in ("none", "relu", "relu6"):
                raise _Skip("depthwise conv fuses ReLU / ReLU6 only")
            return Layer(node.name, "dwconv", [x.name], out.name, p,
                         np.ascontiguousarray(w[:, 0]), b.astype(np.int32))
        raise _Skip(f"grouped conv with group {group}")

    def standalone_act(self, node, out: TensorInfo, act: str | None = None, src: TensorInfo | None = None) -> Layer:
        """A standalone activation on the ALU (ACT): the input shifted left by ``shift_in`` so the
        rounding shift ``shift_cut = ipos + shift_in − opos`` is >= 0 (plus the hard-swish guard
        bits where they fit the 5-bit shift)."""
        x = src if src is not None else self.tensors[self.act_input(node.input[0])]
        act = act or self.act_kind(node)
        if (x.h, x.w, x.c) != (out.h, out.w, out.c):
            raise _Skip("activation output shape differs from its input's")
        shift_in = max(0, out.pos - x.pos)
        if act in ("hardswish", "hardsigmoid"):
            shift_in = min(31, shift_in + 4)
            if out.pos + kernels.HS_GUARD < 0 or out.pos > 31:
                raise _Skip(f"{act} needs output position + guard bits >= 0 and position <= 31")
        if shift_in > 31:
            raise _Skip("activation input shift above 31")
        cut = x.pos + shift_in - out.pos
        if act == "relu6" and x.pos + shift_in < 0:
            raise _Skip("relu6 needs an input position >= 0")
        if cut > 63:
            raise _Skip(f"activation rounding shift {cut} above 63")
        p = {"act": ACT_CODES[act], "shift_in": shift_in, "shift_cut": cut, "act_pos": out.pos}
        return Layer(node.name, "act", [x.name], out.name, p)

    def reshape(self, node, out: TensorInfo) -> Layer:
        """Reshape / Flatten whose HWC byte order is unchanged (same H, W, C, or a 1×1 pixel
        with the same channels): a view of its input, like a channel slice."""
        x = self.tensors[self.act_input(node.input[0])]
        if out.pos != x.pos:
            raise _Skip(f"{node.op_type} output position differs from its input's")
        if (x.h, x.w, x.c) != (out.h, out.w, out.c):
            raise _Skip(f"{node.op_type} from {x.c}x{x.h}x{x.w} to {out.c}x{out.h}x{out.w} reorders the "
                        f"HWC bytes (needs a transpose copy)")
        return Layer(node.name, "slice", [x.name], out.name, {"offset": 0})

    def const_operand(self, name: str, c: int) -> tuple[np.ndarray, int] | None:
        """An int8 constant operand (scalar or per-channel ``(1, C, 1, 1)`` / ``(C, 1, 1)``) → the
        ``c`` channel bytes and its position; None when ``name`` is not a dequantized constant."""
        node = self.G.prod.get(name)
        if node is None or node.op_type != "DequantizeLinear" or node.input[0] in self.tensors:
            return None
        q, pos = self.const_dq(name, np.int8)
        if q.size == 1:
            return np.full(c, int(q.reshape(())), np.int8), pos
        shape = tuple(int(d) for d in q.shape)
        if q.size == c and shape[-2:] == (1, 1) and len(shape) in (3, 4) and shape[-3] == c \
                and all(d == 1 for d in shape[:-3]):
            return np.ascontiguousarray(q.reshape(c)), pos
        raise _Skip(f"constant operand of shape {list(shape)} is neither scalar nor per-channel")

    def elew(self, node, out: TensorInfo, act: str) -> Layer:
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
            raise _Skip("eltwise output shape differs from both inputs")
        if (b.h, b.w, b.c) != (a.h, a.w, a.c):
            if node.op_type == "Mul" and (b.h, b.w, b.c) == (1, 1, a.c):
                bcast = True
            else:
                raise _Skip("eltwise broadcast other than a per-channel multiplier")
        if node.op_type == "Add":
            common = max(a.pos, b.pos)
            p = {"kind": 0, "shift_a": common - a.pos, "shift_b": common - b.pos,
                 "shift_out": common - out.pos, "act": ACT_CODES[act], "bcast": bcast}
            if p["shift_a"] > 31 or p["shift_b"] > 31:
                raise _Skip("eltwise input shifts above 31")
        else:
            p = {"kind": 1, "shift_a": 0, "shift_b": 0, "shift_out": a.pos + b.pos - out.pos,
                 "act": ACT_CODES[act], "bcast": bcast}
        if not -64 <= p["shift_out"] <= 63:
            raise _Skip("eltwise output shift outside [-64, 63]")
        return Layer(node.name, "elew", [a.name, b.name], out.name, p)

    def elew_const(self, node, a: TensorInfo, cst: tuple[np.ndarray, int], out: TensorInfo, act: str) -> Layer:
        """Add / Mul of a DPU tensor and a scalar or per-channel int8 constant: ELEW with the
        constant's ``c`` bytes broadcast over pixels (loaded from PARAM)."""
        vals, bpos = cst
        if (a.h, a.w, a.c) != (out.h, out.w, out.c):
            raise _Skip("eltwise output shape differs from its input's")
        if node.op_type == "Add":
            common = max(a.pos, bpos)
            p = {"kind": 0, "shift_a": common - a.pos, "shift_b": common - bpos,
                 "shift_out": common - out.pos, "act": ACT_CODES[act], "bcast": True}
            if p["shift_a"] > 31 or p["shift_b"] > 31:
                raise _Skip("eltwise input shifts above 31")
        else:
            p = {"kind": 1, "shift_a": 0, "shift_b": 0, "shift_out": a.pos + bpos - out.pos,
                 "act": ACT_CODES[act], "bcast": True}
        if not -64 <= p["shift_out"] <= 63:
            raise _Skip("eltwise output shift outside [-64, 63]")
        p["const"] = True
        return Layer(node.name, "elew", [a.name], out.name, p, weights=vals)

    def pool(self, node, out: TensorInfo) -> Layer:
        x = self.tensors[self.act_input(node.input[0])]
        if node.op_type == "GlobalAveragePool":
            kh, kw, sh, sw, pads, mode = x.h, x.w, 1, 1, (0, 0, 0, 0), 1
        else:
            if attr(node, "ceil_mode", 0) or any(d != 1 for d in attr(node, "dilations", [1, 1])):
                raise _Skip("ceil_mode or dilation in pooling")
            if attr(node, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
                raise _Skip("auto_pad in pooling")
            kh, kw = attr(node, "kernel_shape")
            sh, sw = attr(node, "strides", [1, 1])
            pt, pl, pb, pr = attr(node, "pads", [0, 0, 0, 0])
            pads = (pt, pb, pl, pr)
            mode = 0 if node.op_type == "MaxPool" else 1
            if len(node.output) > 1 and node.output[1]:
                raise _Skip("MaxPool indices output")
            if mode == 1 and any(pads) and not attr(node, "count_include_pad", 0):
                raise _Skip("padded AveragePool without count_include_pad")
            if max(pads) >= min(kh, kw) and max(pads) > 0 or max(pads) > 15:
                raise _Skip("pooling padding not below the kernel")
        if kh > 256 or kw > 256 or sh > 63 or sw > 63:
            raise _Skip("pooling kernel > 256 or stride > 63")
        p = {"mode": mode, "kh": kh, "kw": kw, "sh": sh, "sw": sw, "pads": pads, "mult": 1, "shift": 0}
        if mode == 0:
            if out.pos != x.pos:
                raise _Skip("MaxPool output position differs from its input's")
        else:
            p["mult"], p["shift"] = avg_multiplier(kh * kw, out.pos - x.pos)
        return Layer(node.name, "pool", [x.name], out.name, p)

    def resize(self, node, out: TensorInfo) -> Layer:
        x = self.tensors[self.act_input(node.input[0])]
        mode = attr(node, "mode", b"nearest")
        mode = mode.decode() if isinstance(mode, bytes) else mode
        if mode != "nearest":
            raise _Skip(f"Resize mode {mode}")
        if out.pos != x.pos:
            raise _Skip("Resize output position differs from its input's")
        if out.h % x.h or out.w % x.w or out.c != x.c:
            raise _Skip("Resize by a non-integer factor")
        fh, fw = out.h // x.h, out.w // x.w
        ctm = attr(node, "coordinate_transformation_mode", b"half_pixel")
        ctm = ctm.decode() if isinstance(ctm, bytes) else ctm
        nm = attr(node, "nearest_mode", b"round_prefer_floor")
        nm = nm.decode() if isinstance(nm, bytes) else nm
        ok = (ctm == "asymmetric" and nm == "floor") or \
             (ctm in ("half_pixel", "pytorch_half_pixel") and nm.startswith("round")) or \
             (ctm == "asymmetric" and nm == "round_prefer_floor" and fh <= 2 and fw <= 2)
        if not ok:
            raise _Skip(f"nearest Resize with {ctm}/{nm} does not repeat pixels")
        if fh > 63 or fw > 63:
            raise _Skip("Resize factor above 63")
        return Layer(node.name, "upsample", [x.name], out.name, {"fh": fh, "fw": fw})

    def channel_slice(self, node, name: str, out: TensorInfo) -> Layer:
        """Split / Slice along channels: the output is a view of the input (addressing)."""
        x = self.tensors[self.act_input(node.input[0])]
        if out.pos != x.pos or (out.h, out.w) != (x.h, x.w):
            raise _Skip(f"{node.op_type} output position or spatial size differs from its input's")
        if node.op_type == "Split":
            if attr(node, "axis", 0) not in (1, -3):
                raise _Skip("Split along an axis other than channels")
            offs, off = {}, 0
            for o in node.output:
                offs[o] = off
                sh = self.G.shapes.get(o)
                if sh is None or len(sh) != 4 or sh[1] is None:
                    raise _Skip("Split output without a static shape")
                off += int(sh[1])
            start = offs[name]
        else:
            args = [self.G.const(i) if i else None for i in node.input[1:5]]
            starts, ends, axes, steps = (args + [None] * 4)[:4]
            if starts is None or ends is None or starts.size != 1 or axes is None \
                    or int(axes.reshape(-1)[0]) not in (1, -3) \
                    or (steps is not None and int(steps.reshape(-1)[0]) != 1):
                raise _Skip("Slice other than a unit-step slice along channels")
            start = int(starts.reshape(-1)[0])
            start = max(0, start + x.c) if start < 0 else min(start, x.c)
        if start + out.c > x.c:
            raise _Skip("channel slice outside its input")
        return Layer(node.name, "slice", [x.name], out.name, {"offset": start})

    def concat(self, node, out: TensorInfo) -> Layer:
        if attr(node, "axis") not in (1, -3):
            raise _Skip("Concat along an axis other than channels")
        ins = [self.tensors[self.act_input(n)] for n in node.input]
        if any(t.pos != out.pos or (t.h, t.w) != (out.h, out.w) for t in ins):
            raise _Skip("Concat inputs differ in position or spatial size from the output")
        return Layer(node.name, "concat", [t.name for t in ins], out.name)


_ACT_OPS = ("Relu", "Clip", "LeakyRelu", "HardSwish", "HardSigmoid")
_DPU_LIKE = {"Conv", "ConvTranspose", "Add", "Mul", "MaxPool", "AveragePool", "GlobalAveragePool",
             "Resize", "Concat", "Split", "Slice", "Reshape", "Flatten", *_ACT_OPS}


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
        raise _Skip("average pool multiplier underflows")
    return best


def lower(model: onnx.ModelProto) -> Lowered:
    """Split ``model`` into DPU layers and CPU nodes, then into ordered segments."""
    L = _Lowerer(model)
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
    return Lowered(L.tensors, segments, L.fallbacks, gi, go, opset)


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
