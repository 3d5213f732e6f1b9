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

from lsc.errors import LscInputError
from lsc.ir.graph import attr, constant_node_value, consumers, graph_output_names, initializer_map, producers, \
    topological_sort, value_dtypes, value_shapes

ACT_CODES = {"none": 0, "relu": 1, "relu6": 2, "leaky": 3, "hardswish": 4, "hardsigmoid": 5}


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
    """A node that looks like a DPU op but cannot be lowered (message = the reason)."""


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
                if src.op_type in _DPU_LIKE:
                    self.fallbacks.append({"node": src.name, "op_type": src.op_type, "reason": str(exc)})
                continue
            self.layer_of_q[q.output[0]] = layer

    def _single_use(self, name: str) -> bool:
        return len(self.G.cons.get(name, [])) == 1 and name not in self.G.outputs

    def match(self, q: onnx.NodeProto, src: onnx.NodeProto) -> Layer:
        G = self.G
        out = self.tensors[q.output[0]]
        act, act_nodes = "none", []
        main = src
        if src.op_type in ("Relu", "Clip", "LeakyRelu", "HardSwish", "HardSigmoid"):
            inner = G.prod.get(src.input[0])
            if inner is not None and inner.op_type in ("Conv", "ConvTranspose", "Add") \
                    and self._single_use(inner.output[0]):
                act = self.act_kind(src)
                if inner.op_type == "Add" and act != "relu":
                    raise _Skip("eltwise add fuses ReLU only")
                main, act_nodes = inner, [src]
            else:
                raise _Skip(f"standalone {src.op_type} is not lowered")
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
        else:
            raise _Skip(f"{kind} has no DPU lowering")
        layer.nodes = names
        return layer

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
        if not -32 <= p["shift_bias"] <= 31:
            raise _Skip(f"shift_bias {p['shift_bias']} outside [-32, 31]")
        if act in ("relu6", "hardswish", "hardsigmoid") and (out.pos < 0 or out.pos > 31):
            raise _Skip(f"{act} needs an output position in [0, 31]")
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

    def elew(self, node, out: TensorInfo, act: str) -> Layer:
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


_DPU_LIKE = {"Conv", "ConvTranspose", "Add", "Mul", "MaxPool", "AveragePool", "GlobalAveragePool",
             "Resize", "Concat", "Split", "Slice", "Relu", "Clip", "LeakyRelu", "HardSwish", "HardSigmoid"}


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
