"""Receptive-field patches of a 2-D Conv at sampled output positions, and the weight layout
that multiplies them: the shared data path of the two numpy-only reconstructions
(``lsc.calib.reconstruct``, AdaRound on the DPU's integer weights, and
``lsc.passes.silu_reconstruct``, the refit after SiLU → HardSwish).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

from lsc.ir.graph import attr


@dataclass(frozen=True)
class ConvGeometry:
    """A 2-D Conv's window: kernel, stride, dilation, pads (top, left, bottom, right), groups."""

    kh: int
    kw: int
    stride: tuple[int, int]
    dilation: tuple[int, int]
    pads: tuple[int, int, int, int]   # top, left, bottom, right
    group: int


def conv_geometry(node: onnx.NodeProto, w: np.ndarray) -> ConvGeometry:
    """The geometry of Conv ``node`` with weight ``w`` (O, C/g, kh, kw)."""
    pads = [int(v) for v in (attr(node, "pads", None) or [0, 0, 0, 0])]
    return ConvGeometry(int(w.shape[2]), int(w.shape[3]),
                        tuple(int(v) for v in (attr(node, "strides", None) or [1, 1])),
                        tuple(int(v) for v in (attr(node, "dilations", None) or [1, 1])),
                        (pads[0], pads[1], pads[2], pads[3]), int(attr(node, "group", 1) or 1))


def padded(x: np.ndarray, geo: ConvGeometry) -> np.ndarray:
    """A (1, C, H, W) input as the conv reads it: (H + pads, W + pads, C), zero padded. Pad
    once per input and take every position set from it with ``patches``."""
    t, l, b, r = geo.pads
    return np.pad(np.asarray(x, np.float32)[0].transpose(1, 2, 0), ((t, b), (l, r), (0, 0)))


def patches(xp: np.ndarray, geo: ConvGeometry, flat: np.ndarray, out_w: int) -> np.ndarray:
    """The receptive-field patches of a ``padded`` input at output positions ``flat``
    (row-major in an output of width ``out_w``): (g, P, kh·kw·C/g)."""
    oy, ox = np.divmod(flat, out_w)
    iy = oy[:, None] * geo.stride[0] + np.arange(geo.kh) * geo.dilation[0]
    ix = ox[:, None] * geo.stride[1] + np.arange(geo.kw) * geo.dilation[1]
    p = xp[iy[:, :, None], ix[:, None, :]]                            # (P, kh, kw, C)
    g, c = geo.group, xp.shape[2]
    p = p.reshape(len(flat), geo.kh, geo.kw, g, c // g).transpose(3, 0, 1, 2, 4)
    return np.ascontiguousarray(p.reshape(g, len(flat), geo.kh * geo.kw * (c // g)))


def weight_layout(w: np.ndarray, geo: ConvGeometry) -> np.ndarray:
    """ONNX (O, C/g, kh, kw) → (g, O/g, kh·kw·C/g), the order of ``patches``."""
    o, cpg = w.shape[:2]
    g = geo.group
    return np.ascontiguousarray(w.reshape(g, o // g, cpg, geo.kh, geo.kw)
                                .transpose(0, 1, 3, 4, 2).reshape(g, o // g, -1))


def onnx_layout(wl: np.ndarray, geo: ConvGeometry, cpg: int) -> np.ndarray:
    """Inverse of ``weight_layout``."""
    g, opg = wl.shape[:2]
    return (wl.reshape(g, opg, geo.kh, geo.kw, cpg).transpose(0, 1, 4, 2, 3)
            .reshape(g * opg, cpg, geo.kh, geo.kw))
