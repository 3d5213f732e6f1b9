"""Tiny seeded ONNX graphs for the calibration tests (built with onnx.helper)."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


class _B:
    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.nodes, self.inits = [], []
        self.k = 0

    def init(self, arr, name):
        self.inits.append(numpy_helper.from_array(np.asarray(arr), name))
        return name

    def conv(self, x, cin, cout, k=3, stride=1, act=None, group=1, wscale=None, name=None):
        self.k += 1
        n = name or f"conv{self.k}"
        std = wscale or (1.5 / np.sqrt(cin // group * k * k))
        w = self.rng.normal(0, std, (cout, cin // group, k, k)).astype(np.float32)
        b = self.rng.normal(0, 0.1, cout).astype(np.float32)
        self.init(w, f"{n}.w")
        self.init(b, f"{n}.b")
        self.nodes.append(helper.make_node("Conv", [x, f"{n}.w", f"{n}.b"], [f"{n}.y"], name=n,
                                           kernel_shape=[k, k], strides=[stride, stride],
                                           pads=[k // 2] * 4, group=group))
        y = f"{n}.y"
        if act == "relu":
            self.nodes.append(helper.make_node("Relu", [y], [f"{n}.a"], name=f"{n}.relu"))
            y = f"{n}.a"
        elif act == "relu6":
            lo, hi = self.init(np.float32(0), f"{n}.lo"), self.init(np.float32(6), f"{n}.hi")
            self.nodes.append(helper.make_node("Clip", [y, lo, hi], [f"{n}.a"], name=f"{n}.clip"))
            y = f"{n}.a"
        elif act == "hardswish":
            self.nodes.append(helper.make_node("HardSwish", [y], [f"{n}.a"], name=f"{n}.hs"))
            y = f"{n}.a"
        return y

    def op(self, op, inputs, name, **kw):
        self.nodes.append(helper.make_node(op, inputs, [f"{name}.y"], name=name, **kw))
        return f"{name}.y"

    def model(self, inputs, outputs):
        g = helper.make_graph(self.nodes, "net", inputs, outputs, self.inits)
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        return onnx.shape_inference.infer_shapes(m)


def mixed_net(size=32, seed=0) -> onnx.ModelProto:
    """Conv+ReLU, Conv+ReLU6, MaxPool, Add, Concat, Resize, Conv+HardSwish, head Conv, and a
    CPU tail (Sigmoid). DPU nodes: everything but the Sigmoid (see ``dpu_nodes``)."""
    b = _B(seed)
    x = b.conv("images", 3, 8, act="relu")
    y = b.conv(x, 8, 8, act="relu6")
    s = b.op("Add", [x, y], "add1")
    p = b.op("MaxPool", [s], "pool1", kernel_shape=[2, 2], strides=[2, 2])
    z = b.conv(p, 8, 16, act="hardswish")
    z2 = b.conv(z, 16, 8, k=1, act="relu")
    scales = b.init(np.array([1, 1, 2, 2], np.float32), "up.scales")
    u = b.op("Resize", [z2, "", scales], "up", mode="nearest")
    c = b.op("Concat", [u, s], "cat", axis=1)
    h = b.conv(c, 16, 4, k=1, name="head")
    o = b.op("Sigmoid", [h], "sig")
    b.nodes[-1].output[0] = "scores"
    b.nodes.append(helper.make_node("Identity", [h], ["logits"], name="logits_id"))
    return b.model([helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])],
                   [helper.make_tensor_value_info("scores", TensorProto.FLOAT, None),
                    helper.make_tensor_value_info("logits", TensorProto.FLOAT, None)])


def dpu_nodes(model: onnx.ModelProto) -> set[str]:
    return {n.name for n in model.graph.node if n.op_type not in ("Sigmoid", "Identity")}


def relu_chain(size=32, seed=1, uneven=True) -> onnx.ModelProto:
    """Conv-ReLU-Conv-ReLU-Conv with deliberately uneven per-channel weight ranges (CLE)."""
    b = _B(seed)
    x = b.conv("images", 3, 16, act="relu")
    x = b.conv(x, 16, 16, act="relu")
    out = b.conv(x, 16, 8, k=1)
    if uneven:
        # scale output channels of conv1 / conv2 by powers spanning 2^-4 … 2^4 and undo it
        # downstream: the float function is unchanged, per-tensor ranges become uneven
        inits = {t.name: t for t in b.inits}
        for first, second in (("conv1", "conv2"), ("conv2", "conv3")):
            w1 = numpy_helper.to_array(inits[f"{first}.w"]).copy()
            b1 = numpy_helper.to_array(inits[f"{first}.b"]).copy()
            w2 = numpy_helper.to_array(inits[f"{second}.w"]).copy()
            s = (2.0 ** np.linspace(-4, 4, w1.shape[0])).astype(np.float32)
            b.rng.shuffle(s)
            w1 *= s[:, None, None, None]
            b1 *= s
            w2 /= s[None, :, None, None]
            for name, arr in ((f"{first}.w", w1), (f"{first}.b", b1), (f"{second}.w", w2)):
                inits[name].CopyFrom(numpy_helper.from_array(arr, name))
    b.nodes[-1].output[0] = "out"
    return b.model([helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])],
                   [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])


def textured(n, size=32, seed=0, channels=3) -> np.ndarray:
    """n smooth random images in [0, 1], (n, C, size, size) float32."""
    rng = np.random.default_rng(seed)
    base = rng.random((n, channels, size // 4, size // 4)).astype(np.float32)
    up = base.repeat(4, axis=2).repeat(4, axis=3)
    noise = rng.random((n, channels, size, size)).astype(np.float32) * 0.3
    contrast = rng.uniform(0.2, 1.0, (n, 1, 1, 1)).astype(np.float32)
    return np.clip((up * 0.7 + noise) * contrast, 0, 1).astype(np.float32)
