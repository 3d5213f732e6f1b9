"""Empirical bias correction (Nagel et al. 2019, §4.2, the empirical variant).

For every quantized conv l and output channel c, the bias moves so that the layer output
the next layer reads, a_l = act(y_l) (after the fused activation, before its Q/DQ), has
the float model's mean:  E[a_l,q[c]] = E[a_l,fp[c]], E over the calibration images and all
spatial positions, with every upstream layer already corrected (layer by layer, in
topological order). Matching the post-activation mean (not the pre-activation one)
matters: with quantization noise e, E[relu(y + e)] > E[relu(y)], so equal pre-activation
means leave a positive bias after every ReLU, which compounds through the network.

Cost: the literal algorithm needs one pass over the calibration set per layer depth (49
for YOLOv8-seg). Here each *sweep* is one forward per image through the partially
corrected quantized model that measures every layer at once: the residual
r_l = E[a_fp] − E[a_q] and the mean activation slope p_l = E[act'(y_q)] per channel
(ReLU: 1[y>0]; ReLU6: 1[0<y<6]; LeakyReLU: 1 or α; HardSwish: 0 / (2y+3)/6 / 1;
HardSigmoid: α inside (0, 1); linear: 1). The layer-by-layer solve then runs in
topological order on the measured statistics: the change in mean that the corrections
of upstream layers cause at layer l is propagated to first order (conv: Σ_{k,i} W[c,i,k]·μ_i;
fused activation: × p; Add: sum; Concat: concatenation; Split on channels: slices;
MaxPool / Resize / pooling / Q/DQ: unchanged; other ops: none), and layer l's correction is
δ_l += r_l / max(p_l, 0.1) − (upstream-induced pre-activation shift). Exact for linear
paths away from padding; the next sweep re-measures on the corrected model and solves
for what is left. ``sweeps`` correction sweeps (default 2) plus one final measuring pass;
the final residual of every layer is reported (``residual_max``).

Guard. The first-order solve assumes quantization noise small against the activations;
where it is not (seen on randomly initialized YOLOv8n-seg at 320, whose INT8 output error
is ~45 %), the sweeps can move the means the wrong way. So each sweep's state is scored
by the INT8-vs-FP32 output error on the held-out evaluation images and the best one is
kept; if none beats the uncorrected model, the correction is not applied and the report
says so (``applied: false`` with the per-sweep errors).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import onnx

from lsc.calib.observers import ChannelMean

MIN_SLOPE = 0.1


def act_derivative(spec, y: np.ndarray) -> np.ndarray:
    a = spec.act
    if a is None:
        return np.ones_like(y)
    if a == "Relu":
        return (y > 0).astype(np.float32)
    if a == "Clip":
        return ((y > 0) & (y < 6)).astype(np.float32)
    if a == "LeakyRelu":
        return np.where(y > 0, 1.0, spec.act_alpha).astype(np.float32)
    if a == "HardSwish":
        return np.where(y < -3, 0.0, np.where(y > 3, 1.0, (2 * y + 3) / 6)).astype(np.float32)
    if a == "HardSigmoid":
        z = spec.act_alpha * y + spec.act_beta
        return np.where((z > 0) & (z < 1), spec.act_alpha, 0.0).astype(np.float32)
    raise ValueError(f"no derivative for activation {a!r}")


def conv_depths(model: onnx.ModelProto, convs: list) -> dict[str, int]:
    """Conv node → 1 + max depth of the convs upstream of it (0 for none)."""
    conv_names = {c.node for c in convs}
    level: dict[str, int] = {}
    depth: dict[str, int] = {}
    for n in model.graph.node:
        lvl = max((level.get(t, 0) for t in n.input if t), default=0)
        if n.name in conv_names:
            lvl += 1
            depth[n.name] = lvl
        for o in n.output:
            level[o] = lvl
    return depth


def prune(model: onnx.ModelProto, outputs: list[str]) -> onnx.ModelProto:
    """A copy computing only ``outputs`` (nodes they do not depend on removed)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    need = set(outputs)
    keep = []
    for n in reversed(list(g.node)):
        if any(o in need for o in n.output):
            keep.append(n)
            need.update(t for t in n.input if t)
    keep.reverse()
    del g.node[:]
    g.node.extend(keep)
    typed = {vi.name: vi for vi in list(g.value_info) + list(g.output)}
    del g.output[:]
    for name in dict.fromkeys(outputs):
        g.output.append(typed[name] if name in typed else onnx.ValueInfoProto(name=name))
    used = {t for n in keep for t in n.input}
    inits = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(inits)
    ins = [i for i in g.input if i.name in used or i.name in need]
    del g.input[:]
    g.input.extend(ins)
    return m


def _measure(qmodel, info, convs, feeds, make_runner, with_slopes: bool):
    qn = info["qname"]
    pre = [qn.get(c.output, c.output) for c in convs]
    post = [qn.get(c.qpoint, c.qpoint) for c in convs]
    run = make_runner(prune(qmodel, list(dict.fromkeys(pre + post))), pre + post)
    means = {c.node: ChannelMean() for c in convs}
    slopes = {c.node: ChannelMean() for c in convs if with_slopes and c.act is not None}
    for feed in feeds():
        outs = run({k: v for k, v in feed.items()})
        for c, a, b in zip(convs, pre, post):
            means[c.node].update(outs[b])
            if c.node in slopes:
                slopes[c.node].update(act_derivative(c, outs[a]))
    return ({k: v.mean() for k, v in means.items()}, {k: v.mean() for k, v in slopes.items()})


def _conv_shift(w: np.ndarray, group: int, mu: np.ndarray | None) -> np.ndarray:
    """First-order change of a conv's per-channel output mean for input mean change mu."""
    cout = w.shape[0]
    if mu is None:
        return np.zeros(cout)
    ws = w.astype(np.float64).sum(axis=(2, 3))          # (cout, cin/group)
    cpg, opg = ws.shape[1], cout // group
    out = np.zeros(cout)
    for g in range(group):
        out[g * opg:(g + 1) * opg] = ws[g * opg:(g + 1) * opg] @ mu[g * cpg:(g + 1) * cpg]
    return out


def _propagate(model: onnx.ModelProto, convs: list, residual: dict, slopes: dict,
               deltas: dict) -> None:
    """One topological solve: updates ``deltas`` in place (see the module docstring)."""
    from onnx import numpy_helper

    from lsc.ir.graph import attr, initializer_map

    inits = initializer_map(model.graph)
    spec = {c.node: c for c in convs}
    fused_out = {c.output: c for c in convs}
    mu: dict[str, np.ndarray] = {}
    for n in model.graph.node:
        if n.name in spec:
            c = spec[n.name]
            if c.op_type == "Conv":
                w = numpy_helper.to_array(inits[c.weight])
                pre = _conv_shift(w, attr(n, "group", 1) or 1, mu.get(c.input))
            else:                       # ConvTranspose / Gemm: own residual only
                pre = np.zeros_like(residual[c.node])
            slope = slopes.get(c.node, np.ones_like(pre))
            inc = residual[c.node] / np.maximum(slope, MIN_SLOPE) - pre
            deltas[c.node] = deltas[c.node] + inc
            mu[c.output] = pre + inc
            mu[c.qpoint] = slope * (pre + inc)
            continue
        if n.input and n.input[0] in fused_out and n.output[0] == fused_out[n.input[0]].qpoint:
            continue                                         # fused activation, done above
        ins = [mu.get(t) for t in n.input]
        op = n.op_type
        if op in ("MaxPool", "Resize", "AveragePool", "GlobalAveragePool", "Identity",
                  "QuantizeLinear", "DequantizeLinear", "Relu", "HardSwish", "Clip",
                  "LeakyRelu", "Pad") and ins and ins[0] is not None:
            mu[n.output[0]] = ins[0]
        elif op == "Add" and any(v is not None for v in ins[:2]):
            vals = [v for v in ins[:2] if v is not None]
            if len(vals) == 1 or vals[0].shape == vals[1].shape:
                mu[n.output[0]] = sum(vals)
        elif op == "Concat" and attr(n, "axis", 0) in (1, -3) and any(v is not None for v in ins):
            shapes = _channel_counts(model, n.input)
            if shapes is not None:
                mu[n.output[0]] = np.concatenate([v if v is not None else np.zeros(k)
                                                  for v, k in zip(ins, shapes)])
        elif op == "Split" and attr(n, "axis", 0) in (1, -3) and ins and ins[0] is not None:
            counts = _channel_counts(model, list(n.output))
            if counts is not None and sum(counts) == ins[0].shape[0]:
                start = 0
                for o, k in zip(n.output, counts):
                    mu[o] = ins[0][start:start + k]
                    start += k


def _channel_counts(model, names):
    from lsc.ir.graph import value_shapes

    shapes = value_shapes(model)
    out = []
    for t in names:
        s = shapes.get(t)
        if not s or len(s) < 2 or not s[1]:
            return None
        out.append(int(s[1]))
    return out


def correct(build: Callable[[dict[str, np.ndarray]], tuple], model: onnx.ModelProto,
            convs: list, fp_means: dict, feeds: Callable[[], object], make_runner: Callable,
            sweeps: int = 2, score: Callable[[onnx.ModelProto], float | None] | None = None
            ) -> tuple[dict[str, np.ndarray] | None, dict]:
    """Returns (per-conv float bias deltas or None, report section).

    ``build(deltas) -> (qmodel, info)``; ``feeds()`` iterates the calibration feeds;
    ``make_runner(model, names) -> run(feed) -> {name: array}``; ``convs`` are ConvSpec;
    ``fp_means[c.qpoint]`` is the float model's per-channel mean of the layer output;
    ``model`` the float model (shapes inferred) the plan was made on.

    Guard: with ``score(qmodel) -> error`` (the INT8 output error on held-out images), the
    state after each sweep is scored and the best one is kept; when no sweep beats the
    uncorrected model, the deltas are None (correction not applied, reason reported).
    """
    depth = conv_depths(model, convs)
    deltas = {c.node: np.zeros_like(fp_means[c.qpoint]) for c in convs}
    history, errors = [], []
    best, best_err = None, None
    if score is not None:
        best_err = score(build(deltas)[0])
        errors.append(best_err)
    for _ in range(sweeps):
        qmodel, info = build(deltas)
        means, slopes = _measure(qmodel, info, convs, feeds, make_runner, True)
        residual = {c.node: fp_means[c.qpoint] - means[c.node] for c in convs}
        history.append(max(float(np.max(np.abs(r))) for r in residual.values()))
        _propagate(model, convs, residual, slopes, deltas)
        if score is not None:
            e = score(build(deltas)[0])
            errors.append(e)
            if e is not None and best_err is not None and e < best_err:
                best, best_err = {k: v.copy() for k, v in deltas.items()}, e
    if score is None or best_err is None:
        best = deltas
    section = {"sweeps": sweeps, "max_residual_per_pass": history}
    if score is not None:
        section["eval_error_per_sweep"] = errors
    if best is None:
        section.update({"applied": False, "passes": sweeps,
                        "reason": "no sweep lowered the INT8 error on the evaluation images"})
        return None, section
    qmodel, info = build(best)
    final, _ = _measure(qmodel, info, convs, feeds, make_runner, False)
    layers = {}
    for c in convs:
        dl = best[c.node]
        layers[c.node] = {"depth": depth[c.node],
                          "mean_abs_shift": float(np.mean(np.abs(dl))),
                          "max_abs_shift": float(np.max(np.abs(dl))),
                          "residual_max": float(np.max(np.abs(fp_means[c.qpoint] - final[c.node])))}
    history.append(max(v["residual_max"] for v in layers.values()))
    section.update({"applied": True, "passes": sweeps + 1, "layers": layers})
    return best, section
