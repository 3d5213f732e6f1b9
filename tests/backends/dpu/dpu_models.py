"""Tiny float models for DPU-backend tests, quantized with qdq_fixture (seeded)."""

from __future__ import annotations

import numpy as np
from onnx import helper

from qdq_fixture import conv_node, make_model, quantize_model, vinfo


def all_ops_model(act: str = "HardSwish", size: int = 32, seed: int = 0):
    """Conv+Relu (s2), depthwise+Clip(0,6), 1x1 conv + ``act``, MaxPool, conv+LeakyRelu,
    Add, GAP, 1x1 conv + HardSigmoid, per-channel Mul, Resize x2, Concat, ConvTranspose 2x2 s2,
    AveragePool 3x3, then a CPU Sigmoid tail. Returns (float model, quantized model, feeds)."""
    rng = np.random.default_rng(seed)
    inits: dict = {}
    n = [conv_node("c1", "x", "c1o", (8, 3), True, inits, rng, s=2),
         helper.make_node("Relu", ["c1o"], ["r1"], name="relu1"),
         conv_node("c2", "r1", "c2o", (8, 1), True, inits, rng, group=8)]
    inits["six"] = np.array(6, np.float32)
    inits["zero"] = np.array(0, np.float32)
    inits["sc"] = np.array([1, 1, 2, 2], np.float32)
    inits["dw"] = rng.normal(0, 0.2, (32, 4, 2, 2)).astype(np.float32)
    inits["db"] = rng.normal(0, 0.1, 4).astype(np.float32)
    n += [helper.make_node("Clip", ["c2o", "zero", "six"], ["r2"], name="clip2"),
          conv_node("c3", "r2", "c3o", (16, 8), True, inits, rng, k=1),
          helper.make_node(act, ["c3o"], ["h3"], name="act3"),
          helper.make_node("MaxPool", ["h3"], ["mp"], name="mp", kernel_shape=[2, 2], strides=[2, 2]),
          conv_node("c4", "mp", "c4o", (16, 16), True, inits, rng),
          helper.make_node("LeakyRelu", ["c4o"], ["l4"], name="lk4", alpha=26 / 256),
          helper.make_node("Add", ["l4", "mp"], ["a5"], name="add5"),
          helper.make_node("GlobalAveragePool", ["a5"], ["gap"], name="gap"),
          conv_node("c6", "gap", "c6o", (16, 16), True, inits, rng, k=1),
          helper.make_node("HardSigmoid", ["c6o"], ["hsg"], name="hsg", alpha=1 / 6, beta=0.5),
          helper.make_node("Mul", ["a5", "hsg"], ["m7"], name="mul7"),
          helper.make_node("Resize", ["m7", "", "sc"], ["up"], name="up", mode="nearest",
                           coordinate_transformation_mode="asymmetric", nearest_mode="floor"),
          helper.make_node("Concat", ["up", "h3"], ["cat"], name="cat", axis=1),
          helper.make_node("ConvTranspose", ["cat", "dw", "db"], ["dc"], name="dc", kernel_shape=[2, 2],
                           strides=[2, 2]),
          helper.make_node("AveragePool", ["dc"], ["ap"], name="ap", kernel_shape=[3, 3], strides=[1, 1]),
          helper.make_node("Sigmoid", ["ap"], ["out"], name="sig")]
    s = size
    m = make_model(n, [vinfo("x", [1, 3, s, s])], [vinfo("out", [1, 4, s - 2, s - 2])], inits)
    x = rng.normal(0, 1, (1, 3, s, s)).astype(np.float32)
    return m, quantize_model(m, {"x": x}), {"x": x}


def mid_fallback_model(seed: int = 1):
    """Conv → Sigmoid (CPU, mid) → Conv, plus a DPU skip branch joined by Add after the CPU op."""
    rng = np.random.default_rng(seed)
    inits: dict = {}
    n = [conv_node("a", "x", "ao", (8, 3), True, inits, rng),
         helper.make_node("Relu", ["ao"], ["ar"], name="ar"),
         helper.make_node("Sigmoid", ["ar"], ["sg"], name="sg"),
         conv_node("b", "sg", "bo", (8, 8), True, inits, rng),
         helper.make_node("Add", ["bo", "ar"], ["y"], name="add")]
    m = make_model(n, [vinfo("x", [1, 3, 16, 16])], [vinfo("y", [1, 8, 16, 16])], inits)
    x = rng.normal(0, 1, (1, 3, 16, 16)).astype(np.float32)
    return m, quantize_model(m, {"x": x}), {"x": x}


def wide_conv_model(seed: int = 2, size: int = 24):
    """Two 3x3 convs with 64 channels: with small banks they need row bands and channel chunks."""
    rng = np.random.default_rng(seed)
    inits: dict = {}
    n = [conv_node("w1", "x", "w1o", (64, 16), True, inits, rng),
         helper.make_node("Relu", ["w1o"], ["w1r"], name="w1r"),
         conv_node("w2", "w1r", "w2o", (48, 64), True, inits, rng, s=2),
         helper.make_node("MaxPool", ["w2o"], ["y"], name="mp", kernel_shape=[3, 3], strides=[1, 1],
                          pads=[1, 1, 1, 1])]
    m = make_model(n, [vinfo("x", [1, 16, size, size])], [vinfo("y", [1, 48, size // 2, size // 2])], inits)
    x = rng.normal(0, 1, (1, 16, size, size)).astype(np.float32)
    return m, quantize_model(m, {"x": x}), {"x": x}
