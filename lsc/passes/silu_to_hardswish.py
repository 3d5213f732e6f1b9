"""silu-to-hardswish: replace SiLU / Swish by HardSwish, then compensate the mean shift.

Legalizing (changes semantics): the DPU runs HardSwish but not Sigmoid (paper §III-B,
"Activation function replacement").

Rewrite rules (a near miss is recorded with its reason; ``ctx.debug`` reports them):

- ``mul-sigmoid``: ``Mul(x, Sigmoid(x))`` with the operands in either order, and
  ``Mul(x, Sigmoid(Mul(x, β)))`` with a constant scalar ``β == 1`` → ``HardSwish(x)``.
  Near misses: ``β ≠ 1`` (that is x·σ(βx), a different curve), the Sigmoid (or the β Mul)
  output read by another node or being a graph output (then it must stay and nothing
  would be gained).
- ``swish-op``: a single op named ``Swish``/``SiLU``/``Silu`` in any domain (``alpha`` or
  ``beta`` attribute, where present, must be 1) → ``HardSwish(x)``.

``HardSwish(x) = x · min(max(x + 3, 0), 6) / 6`` (ONNX opset ≥ 14; the pass requires it).
The replacement keeps the output tensor name, so graph outputs keep their names, shapes
and dtypes.

Mean-shift compensation (``ctx.options['silu_compensation']``, default on when the context
has a fidelity source). For a replaced activation with output tensor ``h`` (N, C, H, W),
the error ``e = silu(x) − hardswish(x)`` has a per-channel mean ``δ_c`` on calibration
data. If every path from ``h`` reaches Convs (data input) only — directly or through
channel-shift-transparent ops: Split/Concat on axis 1 (which move channel c to another
index), MaxPool, AveragePool without padding, Resize, Add, Identity (for which
``f(x + δ) = f(x) + δ`` per channel) — the shift is folded into the bias of each such
Conv. For a conv with weight ``W`` (O, C/g, kh, kw), groups g, and input-channel shift
``δ``: ``Δb_o = Σ_{c ∈ group(o)} Σ_{kh, kw} W[o, c, kh, kw] · δ_c``. This is exact for
output pixels whose receptive field lies inside the image; at a zero-padded border the
padded taps carry no shift, so Δb over-corrects there by W·δ summed over the padded taps
only (a 3x3 conv with pad 1 on a 20×20 map: 76 of 400 pixels touch the border).

Two ways to measure δ (``ctx.options['silu_compensation_mode']``):

- ``'batch'`` (default): ``δ_c = E[silu(x)_c − hardswish(x)_c]`` with ``x`` taken from the
  unmodified model, every layer from one run over the feeds.
- ``'sequential'``: activations in topological order, grouped into levels (an
  activation's level is the number of compensated activations upstream of its input on
  the deepest path); after each level the biases are updated, so the next level is
  measured on the corrected model: ``δ_c = E_ref[silu(x)_c] − E_cur[hardswish(x')_c]``
  where ``x'`` is the input in the partially compensated model; this also cancels
  upstream drift and reduces to ``E[silu(x) − hardswish(x)]`` when upstream is exact. The
  biases are fed as graph inputs of one session, re-run once per level.
- ``'auto'``: both of the above; the one with the lower fitting error competes with the
  plain model (below); ``stats['fidelity_by_mode']`` holds both.

Measured side by side (held-out relative L2 of the output, docs/passes.md): on conv
chains of depth 5/8/8/12 batch gives 0.106/0.035/0.025/0.082 and sequential
0.104/0.037/0.025/0.084 (uncompensated 0.293/0.155/0.088/0.346); on the tiny YOLOv8-seg
they agree within 2 % too. On a full-width YOLOv8n-seg SE at 320 px (seeded, untrained)
batch makes the fit worse and is rejected, while sequential lowers output1's rel. L2
(1.02 → 0.76 fit) at the cost of output0 (0.17 → 0.22). Neither wins consistently; the
default is the one-run ``'batch'`` (sequential costs one run per level: 43 on YOLOv8).

The pass builds both the uncompensated and the compensated model, measures each against
the unmodified model on the fitting feeds (cosine and relative L2 of every output) and on
held-out feeds (``activation_stats.fit_and_holdout``), and keeps the one with the lower
mean relative L2 on the fitting feeds. ``silu_compensation=False`` keeps the plain
replacement (fidelity is still reported when feeds are available).

Forwards (the pass's cost, N = ``ctx.fidelity_samples``): in batch mode the tapped run of
the unmodified model over the N fitting feeds also gives its outputs there; it runs on the
N held-out feeds once; each candidate (plain, compensated) runs once on both sets: 6N for
the pass and its check, where 9N ran before (docs/calibration.md, "Compile cost"). The
manager's check then finds the kept candidate in ``ctx.forwards`` and runs nothing.

Fidelity where it matters (``lsc.passes.fidelity``). On YOLOv8 outputs (segmentation or
detection) every candidate (plain, compensated, reconstructed) is also measured per head
branch (box / cls / mask_coef / proto rows and outputs: cosine, rel. L2, R²) and at the task
level (detection agreement F1 with the original model: conf 0.25, NMS IoU 0.7, matched at
IoU ≥ 0.5 with the same class), on the held-out feeds (the fitting ones when there are
none): ``stats['branch_fidelity']`` and ``stats['task']`` per candidate, one line in the
pass's report line (``stats['fidelity_line']``). A whole-output cosine hides the damage:
the box rows, in pixels, dominate ``output0``'s norm.

Block-wise reconstruction (``ctx.options['silu_reconstruct']``: ``auto`` (default), ``on``,
``off``; ``lsc compile --silu-reconstruct``). ``lsc.passes.silu_reconstruct`` refits the
convs around the rewritten activations so the model matches the original one (the
teacher), label-free, on the fitting feeds; it starts from the candidate kept above. The
selective update (``improves``) keeps the refit model only if, on the held-out feeds, it
lowers the mean branch rel. L2 without lowering the smallest branch cosine or losing more
than ``F1_DROP_LIMIT`` of detection F1. ``auto`` runs it when the kept candidate has YOLO head outputs and its smallest branch
cosine is below ``silu_reconstruct_min_cosine`` (``DEFAULT_MIN_COSINE``) or its detection F1
below ``silu_reconstruct_min_f1`` (``DEFAULT_MIN_F1``), with a fidelity source;
``stats['reconstruction']`` records the decision, the threshold, per conv the held-back
error before / after, the convs changed and the seconds.

Preconditions: default-domain opset ≥ 14; graph in topological order (ONNX requires it).
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

import numpy as np
import onnx
from onnx import helper, numpy_helper

from lsc.errors import LscInputError
from lsc.ir.graph import attr, remove_unused_initializers, value_shapes
from lsc.ir.ort import make_session, with_outputs
from lsc.passes import activation_stats as st
from lsc.passes import fidelity as fd
from lsc.passes.base import (GraphView, Pass, PassContext, PassResult, RewriteRule, RuleSetPass,
                             infer_shapes, output_fidelity, register)
from lsc.passes.forwards import fingerprint
from lsc.passes.silu_reconstruct import OPTION_FIELDS, ReconConfig, reconstruct

SWISH_OPS = {"Swish", "SiLU", "Silu"}
TRANSPARENT = {"MaxPool", "Resize", "Add", "Identity"}
# ops through which a positive per-channel scale passes unchanged (f(s·x) = s·f(x)); Add is
# not one (its other operand is not scaled)
SCALE_TRANSPARENT = {"MaxPool", "Resize", "Identity"}
MODES = ("batch", "sequential", "auto")
RECON_MODES = ("auto", "on", "off")
MIN_COSINE_KEY, MIN_F1_KEY = "silu_reconstruct_min_cosine", "silu_reconstruct_min_f1"
#: the selective update rejects a reconstruction whose held-out detection F1 falls by more
#: than this (absolute): beyond the one or two detections of noise over a compile's few
#: held-out feeds (measured: DocLayNet's kept refit read -0.038 there and gained +0.055 on 18
#: independent views; an untrained model's refit read -0.27)
F1_DROP_LIMIT = 0.1
DEFAULT_MIN_COSINE = 0.999   # auto reconstructs below this smallest head-branch cosine ...
DEFAULT_MIN_F1 = 0.98        # ... or below this detection agreement F1 (docs/passes.md)


def silu(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return 0.5 * x * (1.0 + np.tanh(0.5 * x))  # x·σ(x) without exp overflow


def hardswish(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x * np.clip(x + 3.0, 0.0, 6.0) / 6.0


def _remove(view: GraphView, node: onnx.NodeProto) -> None:
    for i, n in enumerate(view.graph.node):
        if n is node:
            del view.graph.node[i]
            return


def _only_consumer(view: GraphView, tensor: str, node: onnx.NodeProto) -> bool:
    users = view.consumers.get(tensor, [])
    return tensor not in view.outputs and len(users) == 1 and users[0] is node


def _to_hardswish(node: onnx.NodeProto, x: str, created: list[str]) -> None:
    """Turn ``node`` into ``HardSwish(x)`` in place (same output, same position)."""
    node.op_type = "HardSwish"
    node.domain = ""
    del node.input[:]
    node.input.append(x)
    del node.attribute[:]
    created.append(node.output[0])


class MulSigmoidRule(RewriteRule):
    name = "mul-sigmoid"

    def __init__(self, created: list[str]):
        self.created = created

    def match(self, node, view):
        if node.op_type != "Mul" or node.domain not in ("", "ai.onnx") or len(node.input) != 2:
            return None
        for i in (0, 1):
            x, s = node.input[i], node.input[1 - i]
            sig = view.producer.get(s)
            if sig is None or sig.op_type != "Sigmoid":
                continue
            inner = sig.input[0]
            extra = None
            if inner != x:
                pre = view.producer.get(inner)
                if pre is None or pre.op_type != "Mul" or x not in pre.input:
                    continue
                other = pre.input[1] if pre.input[0] == x else pre.input[0]
                beta = view.const(other)
                if beta is None or beta.size != 1:
                    continue
                beta = float(beta.ravel()[0])
                if beta != 1.0:
                    return f"x*sigmoid(beta*x) with beta={beta:g} != 1 is not SiLU"
                if not _only_consumer(view, inner, sig):
                    return "the beta*x product is read elsewhere"
                extra = pre
            if not _only_consumer(view, s, node):
                return f"sigmoid output {s!r} has another consumer or is a graph output"
            return node, x, sig, extra
        return None

    def rewrite(self, match, view):
        node, x, sig, extra = match
        _to_hardswish(node, x, self.created)
        _remove(view, sig)
        if extra is not None:
            _remove(view, extra)
        return 1


class SwishOpRule(RewriteRule):
    name = "swish-op"

    def __init__(self, created: list[str]):
        self.created = created

    def match(self, node, view):
        if node.op_type not in SWISH_OPS:
            return None
        for key in ("alpha", "beta"):
            v = attr(node, key)
            if v is not None and float(v) != 1.0:
                return f"{node.op_type} with {key}={float(v):g} != 1 is not SiLU"
        if len(node.input) != 1 or len(node.output) != 1:
            return f"{node.op_type} with {len(node.input)} inputs / {len(node.output)} outputs"
        return node

    def rewrite(self, match, view):
        _to_hardswish(match, match.input[0], self.created)
        return 1


class _Rules(RuleSetPass):
    def __init__(self, created: list[str]):
        self.rules = [MulSigmoidRule(created), SwishOpRule(created)]


# ---------------------------------------------------------------------------------------
# Where a per-channel shift of a tensor ends up: Conv sinks with channel maps.

Segments = list[tuple[int, int, int]]  # (source channel, tensor channel, count)


def shift_sinks(view: GraphView, tensor: str, channels: int, shapes: dict[str, tuple],
                transparent: set[str] = TRANSPARENT
                ) -> tuple[list[tuple[onnx.NodeProto, Segments]], str | None]:
    """Conv nodes (and channel maps) that a per-channel shift of ``tensor`` reaches, or a
    reason why the shift cannot be folded into Conv biases (``transparent``: the ops a
    change passes through besides Concat / Split on axis 1 and unpadded AveragePool;
    ``SCALE_TRANSPARENT`` for a per-channel scale)."""
    sinks: list[tuple[onnx.NodeProto, Segments]] = []
    stack: list[tuple[str, Segments]] = [(tensor, [(0, 0, channels)])]
    steps = 0
    while stack:
        steps += 1
        if steps > 10000:
            return [], "shift propagation too long"
        name, segs = stack.pop()
        if name in view.outputs:
            return [], f"{name!r} is a graph output"
        users = []
        for u in view.consumers.get(name, []):
            if not any(u is v for v in users):
                users.append(u)
        if not users:
            return [], f"{name!r} has no consumer"
        for user in users:
            op = user.op_type
            slots = [k for k, v in enumerate(user.input) if v == name]
            if op == "Conv":
                if slots != [0]:
                    return [], f"{name!r} is a Conv weight/bias"
                if view.const(user.input[1]) is None:
                    return [], f"Conv {user.name!r} has a non-constant weight"
                if len(user.input) > 2 and user.input[2] and view.const(user.input[2]) is None:
                    return [], f"Conv {user.name!r} has a non-constant bias"
                sinks.append((user, segs))
            elif op in transparent or (op == "AveragePool" and not any(attr(user, "pads", [0]))
                                       and attr(user, "auto_pad", b"NOTSET") in (b"NOTSET", b"VALID")):
                if op == "Resize" and slots != [0]:
                    return [], f"{name!r} is a Resize parameter"
                stack.extend((user.output[0], segs) for _ in slots)  # x + x shifts by 2δ
            elif op == "Concat" and _axis(user, shapes) == 1:
                offset = 0
                for k, inp in enumerate(user.input):
                    c = shapes.get(inp, (None, None))
                    if len(c) < 2 or c[1] is None:
                        return [], f"Concat {user.name!r}: unknown channel count"
                    if k in slots:
                        stack.append((user.output[0], [(s, t + offset, n) for s, t, n in segs]))
                    offset += c[1]
            elif op == "Split" and _axis(user, shapes) == 1:
                start = 0
                for out in user.output:
                    c = shapes.get(out, (None, None))
                    if len(c) < 2 or c[1] is None:
                        return [], f"Split {user.name!r}: unknown channel count"
                    lo, hi = start, start + c[1]
                    cut = [(s + max(lo - t, 0), max(t, lo) - lo, min(t + n, hi) - max(t, lo))
                           for s, t, n in segs if t < hi and t + n > lo]
                    if cut and out:
                        stack.append((out, cut))
                    start = hi
            else:
                return [], f"{name!r} feeds {op} {user.name!r}, which is not shift-transparent"
    return sinks, None


def _axis(node: onnx.NodeProto, shapes: dict[str, tuple]) -> int | None:
    axis = attr(node, "axis", 0)
    rank = len(shapes.get(node.input[0], ()))
    if axis < 0:
        axis += rank if rank else 0
    return axis


def conv_bias_delta(weight: np.ndarray, group: int, delta_in: np.ndarray) -> np.ndarray:
    """Δb_o = Σ_{c ∈ group(o), kh, kw} W[o, c, kh, kw] · δ_in[c] (float64)."""
    out_ch, cg = weight.shape[:2]
    w = weight.astype(np.float64).reshape(out_ch, cg, -1).sum(axis=2)  # (O, C/g)
    per_group = out_ch // group
    result = np.empty(out_ch)
    for gi in range(group):
        rows = slice(gi * per_group, (gi + 1) * per_group)
        result[rows] = w[rows] @ delta_in[gi * cg:(gi + 1) * cg]
    return result


class _Biases:
    """Per sink Conv (keyed by its output name): weight, group, original bias and the
    accumulated correction Δb (float64)."""

    def __init__(self, view: GraphView):
        self.view = view
        self.convs: dict[str, onnx.NodeProto] = {}
        self.base: dict[str, np.ndarray] = {}
        self.delta: dict[str, np.ndarray] = {}

    def register(self, conv: onnx.NodeProto) -> None:
        key = conv.output[0]
        if key in self.convs:
            return
        weight = self.view.const(conv.input[1])
        old = self.view.const(conv.input[2]) if len(conv.input) > 2 and conv.input[2] else None
        self.convs[key] = conv
        self.base[key] = np.zeros(weight.shape[0]) if old is None else old.astype(np.float64)
        self.delta[key] = np.zeros(weight.shape[0])

    def add(self, conv: onnx.NodeProto, segs: Segments, delta_src: np.ndarray) -> None:
        self.register(conv)
        weight = self.view.const(conv.input[1])
        group = int(attr(conv, "group", 1))
        delta_in = np.zeros(weight.shape[1] * group)
        for s, t, n in segs:
            delta_in[t:t + n] += delta_src[s:s + n]
        self.delta[conv.output[0]] += conv_bias_delta(weight, group, delta_in)

    def values(self) -> dict[str, np.ndarray]:
        return {k: (self.base[k] + self.delta[k]).astype(np.float32) for k in self.convs}

    def as_inputs(self, model: onnx.ModelProto) -> dict[str, str]:
        """Turn the sink Convs' biases of ``model`` (a copy of the view's model) into graph
        inputs, so one session can be re-run with updated biases; returns key → input."""
        names: dict[str, str] = {}
        gen = GraphView(model).names
        for node in model.graph.node:
            key = node.output[0] if node.output else None
            if key in self.convs:
                name = gen(f"{key}_bias_in")
                while len(node.input) < 3:
                    node.input.append("")
                node.input[2] = name
                model.graph.input.append(helper.make_tensor_value_info(
                    name, onnx.TensorProto.FLOAT, [len(self.base[key])]))
                names[key] = name
        return names

    def write(self, model: onnx.ModelProto) -> onnx.ModelProto:
        """Store base + Δb as fresh bias initializers of the sink Convs in ``model``."""
        gen = GraphView(model).names
        values = self.values()
        for node in model.graph.node:
            key = node.output[0] if node.output else None
            if key in values:
                name = gen(f"{node.name or key}_bias_silu_comp")
                model.graph.initializer.append(numpy_helper.from_array(values[key], name))
                while len(node.input) < 3:
                    node.input.append("")
                node.input[2] = name
        remove_unused_initializers(model.graph)
        return model


@register
class SiluToHardSwish(Pass):
    name = "silu-to-hardswish"
    description = "SiLU/Swish → HardSwish, mean shift folded into the following Conv biases"
    preserves_semantics = False
    legalizing = True
    options = {
        "silu_compensation_mode": "mean-shift measurement: batch (default), sequential or auto",
        "silu_reconstruct": "block-wise reconstruction: auto (default: below the threshold), on, off",
        MIN_COSINE_KEY: f"auto reconstructs below this smallest head-branch cosine (default {DEFAULT_MIN_COSINE})",
        MIN_F1_KEY: f"... or below this detection agreement F1 (default {DEFAULT_MIN_F1})",
        **{f"silu_reconstruct_{k}": f"reconstruction setting (default {getattr(ReconConfig(), k)})"
           for k in OPTION_FIELDS}}

    def requires(self, model):
        if st.default_opset(model) < 14:
            return "HardSwish needs default-domain opset >= 14"
        return None

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        mode = ctx.options.get("silu_compensation_mode", "batch")
        if mode not in MODES:
            raise LscInputError(f"silu_compensation_mode {mode!r}: expected one of {MODES}")
        recon = ctx.options.get("silu_reconstruct", "auto")
        if recon not in RECON_MODES:
            raise LscInputError(f"silu_reconstruct {recon!r}: expected one of {RECON_MODES}")
        created: list[str] = []
        rewritten = _Rules(created).run(st.copy_model(model), ctx)
        stats: dict[str, Any] = dict(rewritten.stats)
        stats["replaced"] = len(created)
        if not created:
            stats["compensated_convs"] = 0
            return PassResult(rewritten.model, 0, stats)
        plain = infer_shapes(rewritten.model)
        rewritten.model = None          # the pre-inference copy is not held through the fit
        want = ctx.options.get("silu_compensation", ctx.fidelity_source is not None)
        if not want and ctx.fidelity_source is None and recon != "on":
            stats.update(compensation="off", compensated_convs=0)
            return PassResult(plain, rewritten.changes, stats)
        split = st.fit_and_holdout(ctx, model)
        stats["fidelity_source"] = split.source
        stats["fit_feeds"], stats["holdout_feeds"] = len(split.fit), len(split.holdout)
        # every forward goes through ctx.forwards: the batch fit's tapped reference run also
        # gives the reference outputs, and the manager's check finds the kept model's there
        ref = st.Reference(model, split, ctx.forwards)
        outs = _Outputs(ref, model, split)
        fits: dict[str, tuple[onnx.ModelProto, dict[str, Any]]] = {}
        for m in (("batch", "sequential") if mode == "auto" else (mode,)) if want else ():
            fits[m] = compensate(model, plain, created, split.fit, m, outputs_to=ref)
            if not fits[m][1]["compensated_convs"]:
                break
        fid_plain = outs.fidelity(plain)
        stats["fidelity_uncompensated"] = fid_plain
        if not want:
            stats.update(compensation="off", compensated_convs=0)
            return self._finish(model, plain, created, split, outs, stats, ctx,
                                rewritten.changes, recon)
        tried: dict[str, tuple[onnx.ModelProto, dict[str, Any], dict[str, Any]]] = {}
        for m, (comp, info) in fits.items():
            if not info["compensated_convs"]:
                stats.update(info, compensation="not applicable")
                return self._finish(model, plain, created, split, outs, stats, ctx,
                                    rewritten.changes, recon)
            tried[m] = (comp, info, outs.fidelity(comp))
        best = min(tried, key=lambda k: st.mean_rel_l2(tried[k][2]["fit"]))
        comp, info, fid_comp = tried[best]
        stats.update(info)
        if mode == "auto":
            stats["fidelity_by_mode"] = {k: v[2] for k, v in tried.items()}
        stats["fidelity_compensated"] = fid_comp
        better = st.mean_rel_l2(fid_comp["fit"]) < st.mean_rel_l2(fid_plain["fit"])
        stats["compensation"] = best if better else "rejected (no fidelity gain)"
        stats["kept"] = "compensated" if better else "uncompensated"
        if not better:
            stats["compensable_convs"] = stats["compensated_convs"]
            stats["compensable_activations"] = stats["compensated_activations"]
            stats["compensated_convs"] = stats["compensated_activations"] = 0
        return self._finish(model, plain, created, split, outs, stats, ctx, rewritten.changes,
                            recon, comp if better else None)

    def _finish(self, model, plain, created, split, outs, stats, ctx, changes, recon,
                comp=None) -> PassResult:
        """Branch and task fidelity of the candidates (``comp``: the compensated model when
        it was kept, else None); the reconstruction when asked or when that fidelity is below
        the threshold (``auto``); the kept model."""
        stages = {"plain": plain} if comp is None else {"plain": plain, "compensated": comp}
        report = {k: outs.branch_report(m) for k, m in stages.items()}
        kept, current = (plain, "plain") if comp is None else (comp, "compensated")
        low, why = below_threshold(report[current], ctx.options)
        yolo = report[current]["layout"] is not None
        run_it = recon == "on" or (recon == "auto" and low and yolo and ctx.fidelity_source is not None)
        rec: dict[str, Any] = {"mode": recon, "measured_on": outs.decided_on,
                               "threshold": {"min_branch_cosine": _option(ctx.options, MIN_COSINE_KEY,
                                                                          DEFAULT_MIN_COSINE),
                                             "min_task_f1": _option(ctx.options, MIN_F1_KEY, DEFAULT_MIN_F1)},
                               "below_threshold": low, "why": why,
                               "yolo_head": report[current]["layout"]}
        if run_it:
            t0 = time.perf_counter()
            new, info = reconstruct(model, kept, created, split.fit, recon_config(ctx.options),
                                    scale_sinks(kept, created))
            rec.update(info)
            if info["convs_changed"]:
                stages["reconstructed"] = new
                report["reconstructed"] = outs.branch_report(new)
                gain, why_not = improves(report["reconstructed"], report[current])
                rec["kept"] = gain
                rec["decision"] = (f"kept: {why_not} on the {outs.decided_on} feeds" if gain
                                   else f"rejected: {why_not} on the {outs.decided_on} feeds")
                if gain:
                    kept, current = new, "reconstructed"
                    stats["fidelity_reconstructed"] = outs.fidelity(new)
            else:
                rec.update(kept=False, decision="no conv improved on its held-back positions")
            rec["seconds"] = round(time.perf_counter() - t0, 3)
        else:
            rec["decision"] = ("off" if recon == "off" else
                               "skipped: no fidelity source" if ctx.fidelity_source is None else
                               "skipped: no YOLO head outputs (auto reconstructs YOLO models only)"
                               if not yolo else "skipped: fidelity at or above the threshold")
        stats["branch_fidelity"] = {k: v["branches"] for k, v in report.items()}
        stats["task"] = {k: v["task"] for k, v in report.items()}
        stats["reconstruction"] = rec
        stats["kept_model"] = current
        stats["fidelity_line"] = summary_line(report, current, outs.decided_on)
        return PassResult(kept, changes, stats)


# ---------------------------------------------------------------------------------------
# Fidelity per head branch and task, and the reconstruction's threshold


class _Outputs:
    """Per candidate, one run on the fitting feeds (through the context's cache, which the
    manager's check then finds) and one on the held-out feeds; what is kept is the
    per-output fidelity (as ``Reference.fidelity``) and the per-branch / task figures
    (``lsc.passes.fidelity``) on the deciding feeds, not the outputs themselves."""

    def __init__(self, ref: st.Reference, model: onnx.ModelProto, split: st.FeedSplit):
        self.ref = ref
        self.counts = {"fit": len(split.fit), "holdout": len(split.holdout)}
        self.decided_on = "holdout" if split.holdout else "fit"
        self.shapes = {o.name: tuple(d.dim_value if d.HasField("dim_value") else -1
                                     for d in o.type.tensor_type.shape.dim) for o in model.graph.output}
        first = split.fit[0] if split.fit else {}
        four = [v.shape for v in first.values() if getattr(v, "ndim", 0) == 4]
        self.input_hw = (int(four[0][2]), int(four[0][3])) if four else None
        self._memo: dict[str, tuple[dict, dict]] = {}

    def _measure(self, m: onnx.ModelProto) -> tuple[dict, dict]:
        fp = fingerprint(m)
        if fp not in self._memo:
            fid, report = {}, None
            for which, ref in self.ref.outputs.items():
                pooled = self.ref.run(m, which, fp)
                fid[which] = output_fidelity(ref, pooled)
                if which == self.decided_on:
                    report = self._branches(ref, pooled, self.counts[which])
                del pooled
            self._memo[fp] = (fid, report)
        return self._memo[fp]

    def _branches(self, ref, pooled, n: int) -> dict[str, Any]:
        refs, news = fd.per_feed(ref, self.shapes, n), fd.per_feed(pooled, self.shapes, n)
        if refs is None or news is None:
            return {"layout": None, "branches": {}, "task": "outputs without static shapes"}
        return fd.compare(refs, news, self.input_hw)

    def fidelity(self, m: onnx.ModelProto) -> dict[str, dict[str, dict[str, float]]]:
        return self._measure(m)[0]

    def branch_report(self, m: onnx.ModelProto) -> dict[str, Any]:
        return self._measure(m)[1]


def scale_sinks(model: onnx.ModelProto, acts: list[str]) -> dict[str, list[tuple[str, Segments]]]:
    """Per activation whose every path reaches Conv data inputs through scale-transparent
    ops only: (conv name, channel segments) of those convs, where the reconstruction may
    divide out a per-channel output scale of the activation exactly."""
    view = GraphView(model)
    shapes = value_shapes(model)
    out: dict[str, list[tuple[str, Segments]]] = {}
    for a in acts:
        shape = shapes.get(a)
        if shape is None or len(shape) != 4 or not isinstance(shape[1], int):
            continue
        sinks, reason = shift_sinks(view, a, shape[1], shapes, SCALE_TRANSPARENT)
        if reason is None and sinks:
            out[a] = [(conv.name, segs) for conv, segs in sinks]
    return out


def recon_config(options: dict) -> ReconConfig:
    """The reconstruction's settings from ``silu_reconstruct_<field>`` options (defaults:
    ``ReconConfig``)."""
    base = ReconConfig()
    kw = {}
    for name in OPTION_FIELDS:
        key = f"silu_reconstruct_{name}"
        if key in options:
            kind = type(getattr(base, name))
            try:
                kw[name] = kind(options[key])
            except (TypeError, ValueError):
                raise LscInputError(f"{key} {options[key]!r}: expected a {kind.__name__}")
    return ReconConfig(**kw)


def _option(options: dict, key: str, default: float) -> float:
    v = options.get(key, default)
    try:
        return float(v)
    except (TypeError, ValueError):
        raise LscInputError(f"{key} {v!r}: expected a number")


def _f1(report: dict[str, Any]) -> float | None:
    task = report.get("task")
    return task.get("agreement_f1") if isinstance(task, dict) else None


def below_threshold(report: dict[str, Any], options: dict) -> tuple[bool, str]:
    """Whether a candidate's figures are below the reconstruction threshold, and why."""
    min_cos = _option(options, MIN_COSINE_KEY, DEFAULT_MIN_COSINE)
    min_f1 = _option(options, MIN_F1_KEY, DEFAULT_MIN_F1)
    why = []
    if report["branches"]:
        key, cos = fd.min_cosine(report["branches"])
        if cos < min_cos:
            why.append(f"min branch cosine {cos:.6f} ({key}) < {min_cos:g}")
    f1 = _f1(report)
    if f1 is not None and f1 < min_f1:
        why.append(f"detection agreement F1 {f1:.4f} < {min_f1:g}")
    return bool(why), "; ".join(why) or "at or above the threshold"


def _score(report: dict[str, Any]) -> float:
    """Mean relative L2 over the head branches: lower is better."""
    return float(np.mean([v["rel_l2"] for v in report["branches"].values()])) if report["branches"] \
        else float("inf")


def improves(new: dict[str, Any], cur: dict[str, Any]) -> tuple[bool, str]:
    """The selective update: ``new`` replaces ``cur`` only if it lowers the mean branch
    rel-L2 without lowering the smallest branch cosine, and without losing more than
    ``F1_DROP_LIMIT`` of detection F1. (A smaller F1 drop is not ruled on: over the few
    held-out feeds of a compile F1 moves by one or two detections; docs/passes.md.)"""
    if not _score(new) < _score(cur):
        return False, "no lower mean branch rel-L2"
    if fd.min_cosine(new["branches"])[1] < fd.min_cosine(cur["branches"])[1]:
        return False, "lower min branch cosine"
    f_new, f_cur = _f1(new), _f1(cur)
    if f_new is not None and f_cur is not None and f_new < f_cur - F1_DROP_LIMIT:
        return False, f"detection F1 fell by more than {F1_DROP_LIMIT:g} ({f_cur:.3f} -> {f_new:.3f})"
    return True, "lower mean branch rel-L2, min branch cosine not lower"


def summary_line(report: dict[str, dict[str, Any]], kept: str, which: str) -> str:
    """One line: per candidate, the smallest branch cosine and the detection F1."""
    parts = []
    for name, r in report.items():
        if not r["branches"]:
            continue
        key, cos = fd.min_cosine(r["branches"])
        f1 = _f1(r)
        parts.append(f"{name}{' (kept)' if name == kept else ''}: min branch cosine {cos:.4f} "
                     f"({key})" + (f", detection F1 {f1:.3f}" if f1 is not None else ""))
    return f"{which} feeds: " + "; ".join(parts) if parts else ""


def compensate(reference: onnx.ModelProto, plain: onnx.ModelProto, acts: list[str],
               feeds: list[dict[str, np.ndarray]], mode: str = "batch",
               outputs_to: st.Reference | None = None
               ) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """Fold the per-channel mean shift of each activation in ``acts`` (HardSwish output
    names in ``plain``; the same names are the SiLU outputs in ``reference``) into the
    biases of the Convs it reaches. Returns the compensated copy and stats.

    ``outputs_to``: a ``Reference`` of ``reference`` whose fitting feeds are ``feeds``; the
    batch mode's tapped run also hands it the graph outputs (one forward per feed instead
    of two)."""
    view = GraphView(plain)
    biases = _Biases(view)
    shapes = value_shapes(plain)
    sinks: dict[str, list] = {}
    skipped: list[str] = []
    for name in acts:
        shape = shapes.get(name)
        if shape is None or len(shape) != 4 or shape[1] is None:
            skipped.append(f"{name}: not a 4-D tensor with known channels")
            continue
        found, reason = shift_sinks(view, name, shape[1], shapes)
        if reason:
            skipped.append(f"{name}: {reason}")
        else:
            sinks[name] = found
            for conv, _ in found:
                biases.register(conv)
    info: dict[str, Any] = {"compensated_activations": len(sinks),
                            "compensated_convs": len(biases.convs),
                            "uncompensated_reasons": skipped[:20]}
    if not sinks:
        return st.copy_model(plain), info
    names = list(sinks)
    if mode == "batch":
        inputs = {n: view.producer[n].input[0] for n in names}
        outs = [o.name for o in reference.graph.output] if outputs_to is not None else []
        diff, pooled = _mean_silu_error(reference, feeds, inputs, outs)
        if outputs_to is not None:
            outputs_to.store("fit", pooled)
        for n in names:
            for conv, segs in sinks[n]:
                biases.add(conv, segs, diff[n])
        info["levels"] = 1
    else:
        ref_mean = st.channel_means(reference, feeds, names)
        measure = st.copy_model(plain)
        bias_inputs = biases.as_inputs(measure)
        sess = make_session(with_outputs(measure, names))
        level = st.levels(plain, names)
        by_level: dict[int, list[str]] = defaultdict(list)
        for n in names:
            by_level[level[n]].append(n)
        for lv in sorted(by_level):
            group = by_level[lv]
            extra = {bias_inputs[k]: v for k, v in biases.values().items()}
            cur = _channel_means_session(sess, feeds, group, extra)
            for n in group:
                for conv, segs in sinks[n]:
                    biases.add(conv, segs, ref_mean[n] - cur[n])
        info["levels"] = len(by_level)
    return biases.write(st.copy_model(plain)), info


def _channel_means_session(sess, feeds, names: list[str], extra: dict[str, np.ndarray]
                           ) -> dict[str, np.ndarray]:
    sums: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    for feed in feeds:
        for n, v in zip(names, sess.run(names, {**feed, **extra})):
            v = v.astype(np.float64)
            sums[n] = sums.get(n, 0.0) + v.sum(axis=(0, 2, 3))
            counts[n] = counts.get(n, 0) + v.size // v.shape[1]
    return {n: sums[n] / counts[n] for n in names}


def _mean_silu_error(reference: onnx.ModelProto, feeds, inputs: dict[str, str],
                     outputs: list[str] = ()
                     ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per activation, the channel mean of silu(x) − hardswish(x), x from ``reference``;
    and, from the same run, the graph ``outputs`` pooled as ``st.model_outputs`` pools them."""
    sums: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    taps = sorted(set(inputs.values()))
    pooled: dict[str, list[np.ndarray]] = {o: [] for o in outputs}
    for values in st.tap_runs(reference, feeds, taps + [o for o in outputs if o not in taps]):
        for act, x in inputs.items():
            v = values[x]
            sums[act] = sums.get(act, 0.0) + _silu_error_sum(v)
            counts[act] = counts.get(act, 0) + v.size // v.shape[1]
        for o in outputs:
            pooled[o].append(np.asarray(values[o]).ravel().copy())
    return ({a: s / counts[a] for a, s in sums.items()},
            {o: np.concatenate(v) for o, v in pooled.items()})


_ERROR_BLOCK = 1 << 20     # elements per float64 block of _silu_error_sum (8 MiB each)


def _silu_error_sum(v: np.ndarray) -> np.ndarray:
    """``(silu(v) - hardswish(v)).sum(axis=(0, 2, 3))`` in float64, the same operations in
    the same order (so the same bits), a block of channels at a time (each channel's sum
    is its own reduction) with three float64 temporaries of a block instead of seven of
    the whole tensor."""
    per = max(1, _ERROR_BLOCK // max(1, v.size // max(1, v.shape[1])))
    return np.concatenate([_silu_error_block(v[:, c:c + per]) for c in range(0, v.shape[1], per)])


def _silu_error_block(v: np.ndarray) -> np.ndarray:
    x = np.asarray(v, dtype=np.float64)
    half = 0.5 * x
    t = np.tanh(half)
    t += 1.0
    t *= half                        # silu: 0.5·x·(1 + tanh(0.5·x))
    np.add(x, 3.0, out=half)
    np.clip(half, 0.0, 6.0, out=half)
    half *= x
    half /= 6.0                      # hardswish: x·clip(x + 3, 0, 6)/6
    t -= half
    return t.sum(axis=(0, 2, 3))
