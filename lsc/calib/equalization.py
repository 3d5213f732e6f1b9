"""Cross-layer equalization (Nagel et al. 2019, "Data-Free Quantization", §4.1).

For two consecutive convolutions y = W2 · f(W1 · x + b1) + b2 with f positively
homogeneous (f(s·z) = s·f(z) for s > 0), scaling output channel i of the first conv by
1/s_i and input channel i of the second by s_i is an exact identity. With
r1_i = max|W1[i, ...]| and r2_i = max|W2[:, i, ...]| (over the rows of W2 that read
channel i), s_i = sqrt(r1_i / r2_i) makes both ranges sqrt(r1_i · r2_i), which evens out
the per-channel ranges before per-tensor quantization. Pairs are equalized in graph order
and the sweep repeats until no scale moves by more than 0.1 % (at most 20 sweeps).

Safe paths (documented, checked): Conv → Conv directly, or through exactly one of Relu,
LeakyRelu, PRelu (per-channel slope) or Identity. ReLU6 / Clip, HardSwish, HardSigmoid,
SiLU are NOT positively homogeneous (clip(z/s) ≠ clip(z)/s), so pairs through them are
skipped. Each intermediate tensor must feed only the next op and must not be a graph
output; weights must be initializers used once; the first conv may have any group count,
the second any group count (input channel i is column i mod C/G of the rows of its group).
ConvTranspose is left alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import numpy_helper

from lsc.ir.graph import attr, consumers, initializer_map, producers

SAFE_ACTS = ("Relu", "LeakyRelu", "PRelu", "Identity")
MAX_SWEEPS = 20
TOL = 1e-3


@dataclass
class Pair:
    first: str
    second: str
    via: str | None


def find_pairs(model: onnx.ModelProto, allowed: set[str] | None = None) -> list[Pair]:
    g = model.graph
    inits = initializer_map(g)
    cons = consumers(g)
    prod = producers(g)
    outs = {o.name for o in g.output}
    uses: dict[str, int] = {}
    for n in g.node:
        for t in n.input:
            uses[t] = uses.get(t, 0) + 1

    def ok_conv(n):
        return (n.op_type == "Conv" and len(n.input) > 1 and n.input[1] in inits
                and uses.get(n.input[1], 0) == 1
                and (len(n.input) < 3 or not n.input[2] or
                     (n.input[2] in inits and uses.get(n.input[2], 0) == 1))
                and (allowed is None or n.name in allowed))

    def single(t):
        return len(cons.get(t, [])) == 1 and t not in outs

    pairs = []
    for n2 in g.node:
        if not ok_conv(n2) or n2.input[0] not in prod:
            continue
        via = None
        p = prod[n2.input[0]]
        if p.op_type in SAFE_ACTS:
            if allowed is not None and p.name not in allowed:
                continue
            if p.op_type == "PRelu" and (p.input[1] not in inits or uses.get(p.input[1], 0) != 1):
                continue
            if not single(p.output[0]) or p.input[0] not in prod:
                continue
            via = p
            p = prod[p.input[0]]
        if not ok_conv(p) or not single(p.output[0]):
            continue
        pairs.append(Pair(p.name, n2.name, via.name if via is not None else None))
    return pairs


def _second_blocks(w2: np.ndarray, group: int, c: int):
    """For each input channel i of the second conv: (row slice, column) of W2 reading it."""
    cpg = w2.shape[1]
    if cpg * group != c:
        return None
    opg = w2.shape[0] // group
    return [(slice((i // cpg) * opg, (i // cpg + 1) * opg), i % cpg) for i in range(c)]


def equalize(model: onnx.ModelProto, allowed: set[str] | None = None
             ) -> tuple[onnx.ModelProto, dict]:
    """A copy of ``model`` with all safe pairs equalized, and stats for the report."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    inits = initializer_map(g)
    nodes = {n.name: n for n in g.node}
    pairs = find_pairs(m, allowed)
    arrays = {}
    for n in g.node:
        for t in n.input[1:]:
            if t in inits and t not in arrays:
                arrays[t] = numpy_helper.to_array(inits[t]).astype(np.float64)
    usable = []
    for p in pairs:
        n1, n2 = nodes[p.first], nodes[p.second]
        c = arrays[n1.input[1]].shape[0]
        blocks = _second_blocks(arrays[n2.input[1]], attr(n2, "group", 1) or 1, c)
        if blocks is not None:
            usable.append((p, n1, n2, blocks))
    before = [_spread(arrays[n1.input[1]]) for _, n1, _, _ in usable]
    sweeps = 0
    for sweeps in range(1, MAX_SWEEPS + 1):
        moved = 0.0
        for p, n1, n2, blocks in usable:
            w1, w2 = arrays[n1.input[1]], arrays[n2.input[1]]
            r1 = np.abs(w1.reshape(w1.shape[0], -1)).max(axis=1)
            r2 = np.array([np.abs(w2[rows, col]).max() for rows, col in blocks])
            s = np.where((r1 > 0) & (r2 > 0), np.sqrt(r1 / np.where(r2 > 0, r2, 1)), 1.0)
            s = np.clip(s, 1e-4, 1e4)
            w1 /= s.reshape(-1, *([1] * (w1.ndim - 1)))
            if len(n1.input) > 2 and n1.input[2]:
                arrays[n1.input[2]] /= s
            if p.via is not None and nodes[p.via].op_type == "PRelu":
                pass   # a per-channel slope is unchanged by a positive channel scale
            for i, (rows, col) in enumerate(blocks):
                w2[rows, col] *= s[i]
            moved = max(moved, float(np.max(np.abs(np.log(s)))) if s.size else 0.0)
        if moved < TOL:
            break
    after = [_spread(arrays[n1.input[1]]) for _, n1, _, _ in usable]
    for i, t in enumerate(g.initializer):
        if t.name in arrays:
            dt = numpy_helper.to_array(t).dtype
            g.initializer[i].CopyFrom(numpy_helper.from_array(arrays[t.name].astype(dt), t.name))
    stats = {"pairs": [[p.first, p.second] for p, *_ in usable], "sweeps": sweeps if usable else 0,
             "range_spread_before": _round(before), "range_spread_after": _round(after)}
    return m, stats


def _spread(w: np.ndarray) -> float:
    """max / min of the per-output-channel weight ranges (1 = perfectly even)."""
    r = np.abs(w.reshape(w.shape[0], -1)).max(axis=1)
    r = r[r > 0]
    return float(r.max() / r.min()) if r.size else 1.0


def _round(v):
    return [round(x, 4) for x in v]
