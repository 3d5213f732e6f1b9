"""Layer-wise reconstruction of weight rounding under the DPU's constraints (AdaRound).

The DPU fixes a conv's weights to symmetric int8 at one per-tensor power-of-two position
``p`` (``real = q · 2^-p``, q in [-128, 127]) and its bias to int32 at ``wpos + ipos``.
With the positions already chosen (``qdq.resolve_positions``), the only freedom left in the
weights is the rounding of each ``W · 2^p``: down to ``floor`` or up to ``floor + 1``.
Nearest rounding minimizes each weight's own error, not the layer's output error; AdaRound
(Nagel et al., 2020) learns the up/down choice that minimizes the latter.

Per DPU Conv, in topological order (levels of ``bias_correction.conv_depths``: convs of one
level do not feed each other, so one forward serves the whole level):

- inputs ``x_q``: the conv's input in the QDQ model whose upstream layers are already
  reconstructed (quantized upstream inputs, with their errors); target ``t``: the float
  layer's fused output ``act(W * x + b)`` on float inputs (the float model's tensor at the
  layer's Q point). Both on the K calibration images (``feeds``), no labels.
- soft rounding ``h(V) = clip(sigmoid(V) · (ζ − γ) + γ, 0, 1)`` (rectified sigmoid,
  ζ = 1.1, γ = −0.1), ``W_soft = clip(floor(W · 2^p) + h(V), −128, 127) · 2^-p``, V
  initialized so that ``h(V)`` is the fractional part of ``W · 2^p``;
- loss ``mean((act(W_soft * x_q + b) − t)²) / mean(t²) + λ · mean(1 − |2h − 1|^β)``
  on ``batch`` output positions drawn per step (uniformly over images and pixels; the
  patches are gathered from the stored inputs, so a step costs one matmul each way), with
  no regularizer for the first ``warmup`` fraction of the steps and β annealed linearly
  from ``beta[0]`` to ``beta[1]`` after it; ``λ = reg_weight · `` (the nearest rounding's
  own relative MSE), so the regularizer is on the scale of the error it trades against;
- gradient by hand (the loss is one matmul, a fused activation and a mean; the
  activations' derivatives are ``bias_correction.act_derivative``), Adam, numpy only:
  no optional dependency and no torch in ``lsc.calib`` (the import contract); position
  sampling is seeded per layer from ``seed``, so the same inputs and seed give
  byte-identical weights on one machine and BLAS thread setting (tested; a BLAS may sum
  in another order with another thread count);
- the result ``q = clip(floor(W · 2^p) + [h(V) ≥ 0.5], −128, 127)``; a layer whose hard-rounded
  relative MSE on a fixed set of held-back positions is not below the nearest rounding's
  keeps its nearest rounding (``reason: "no local gain"``).

Selective update: each layer's learned rounding is kept only if the end-to-end output error
of the shipped model on the held-out evaluation images (``score``) does not rise; the
decision is per layer, greedy in topological order, and the report lists every layer.

The learned integers reach every artifact unchanged: they are written into the float model
as ``W' = q · 2^-p`` (exact in float32) that ``qdq.build`` then quantizes at the same
position, and ``fixpos.quantize_weight(W', p) == q`` is checked for every layer.

Not reconstructed (listed with the reason): ConvTranspose and Gemm, convs that are not 2-D,
use ``auto_pad`` or share their weight initializer with another node.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import onnx
from onnx import numpy_helper

from lsc.calib import bias_correction, fixpos
from lsc.errors import LscInternalError
from lsc.ir.graph import attr, initializer_map

ZETA, GAMMA = 1.1, -0.1          # AdaRound's rectified-sigmoid stretch (Nagel et al., 2020)
EVAL_POSITIONS = 4096            # held-back output positions for the local keep/decline check
DEFAULT_ITERS = 200              # gradient steps per layer (``--reconstruct-iters``)


@dataclass(frozen=True)
class ReconConfig:
    iters: int = DEFAULT_ITERS        # gradient steps per layer
    batch: int = 512                  # output positions per step
    lr: float = 2e-2                  # Adam on V
    reg_weight: float = 0.1           # λ in units of the nearest rounding's relative MSE
    beta: tuple[float, float] = (20.0, 2.0)
    warmup: float = 0.2               # fraction of steps without the regularizer
    seed: int = 0


@dataclass(frozen=True)
class _Geometry:
    kh: int
    kw: int
    stride: tuple[int, int]
    dilation: tuple[int, int]
    pads: tuple[int, int, int, int]   # top, left, bottom, right
    group: int


_ACT_FORWARD: dict[str | None, Callable] = {
    None: lambda y, s: y,
    "Relu": lambda y, s: np.maximum(y, 0),
    "Clip": lambda y, s: np.clip(y, 0, 6),
    "LeakyRelu": lambda y, s: np.where(y > 0, y, y * np.float32(s.act_alpha)),
    "HardSwish": lambda y, s: y * np.clip(y + 3, 0, 6) / 6,
    "HardSigmoid": lambda y, s: np.clip(np.float32(s.act_alpha) * y + np.float32(s.act_beta),
                                        0, 1),
}


def _skip_reason(spec, node, inits, uses) -> str | None:
    """Why a conv is not reconstructed, or None."""
    if spec.op_type != "Conv":
        return f"{spec.op_type} is not reconstructed"
    if spec.weight not in inits or uses.get(spec.weight, 0) != 1:
        return "weight initializer shared or missing"
    if len(inits[spec.weight].dims) != 4:
        return "not a 2-D convolution"
    if attr(node, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET", b"VALID", "VALID"):
        return "auto_pad convolutions are not reconstructed"
    if spec.act not in _ACT_FORWARD:
        return f"fused activation {spec.act} is not supported"
    return None


def _geometry(node, w: np.ndarray) -> _Geometry:
    kh, kw = int(w.shape[2]), int(w.shape[3])
    pads = tuple(int(v) for v in (attr(node, "pads", None) or [0, 0, 0, 0]))
    return _Geometry(kh, kw, tuple(int(v) for v in (attr(node, "strides", None) or [1, 1])),
                     tuple(int(v) for v in (attr(node, "dilations", None) or [1, 1])),
                     (pads[0], pads[1], pads[2], pads[3]), int(attr(node, "group", 1) or 1))


def _stack(model, names, feeds, make_runner) -> dict[str, np.ndarray]:
    """{name: (K, H, W, C) float32 channels-last} of ``names`` over the calibration feeds."""
    run = make_runner(bias_correction.prune(model, names), names)
    got: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for feed in feeds():
        outs = run(feed)
        for n in names:
            x = np.asarray(outs[n], np.float32).transpose(0, 2, 3, 1)
            got[n].append(np.ascontiguousarray(x))
    return {n: np.concatenate(v, axis=0) for n, v in got.items()}


class _Layer:
    """One conv's reconstruction data: padded channels-last inputs, targets, weight layout
    (g, cout/g, kh·kw·cin/g) matching the gathered patches (g, P, kh·kw·cin/g)."""

    def __init__(self, spec, geo: _Geometry, w, b, pos: int, xq, target):
        t, l, bo, r = geo.pads
        self.spec, self.geo, self.pos = spec, geo, pos
        self.x = np.pad(xq, ((0, 0), (t, bo), (l, r), (0, 0)))
        self.t = target
        self.cout, self.cpg = int(w.shape[0]), int(w.shape[1])
        g = geo.group
        self.opg = self.cout // g
        wl = w.astype(np.float64).reshape(g, self.opg, self.cpg, geo.kh, geo.kw)
        self.w_int = np.ascontiguousarray(wl.transpose(0, 1, 3, 4, 2).reshape(g, self.opg, -1)
                                          * 2.0 ** pos)
        self.b = (np.zeros(self.cout, np.float32) if b is None else b.astype(np.float32))
        self.t2 = float(np.mean(np.square(target, dtype=np.float64))) or 1.0
        k, ho, wo, _ = target.shape
        self.total = k * ho * wo
        self.shape = (k, ho, wo)

    def patches(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(patches (g, P, kk), targets (P, cout)) at flat output positions ``flat``."""
        geo = self.geo
        k, ho, wo = self.shape
        n, rem = np.divmod(flat, ho * wo)
        oy, ox = np.divmod(rem, wo)
        iy = oy[:, None] * geo.stride[0] + np.arange(geo.kh) * geo.dilation[0]
        ix = ox[:, None] * geo.stride[1] + np.arange(geo.kw) * geo.dilation[1]
        p = self.x[n[:, None, None], iy[:, :, None], ix[:, None, :]]      # (P, kh, kw, cin)
        g = geo.group
        p = p.reshape(len(flat), geo.kh, geo.kw, g, self.cpg).transpose(3, 0, 1, 2, 4)
        return (np.ascontiguousarray(p.reshape(g, len(flat), -1)),
                self.t[n, oy, ox])

    def forward(self, patches: np.ndarray, w_real: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pre-activation (P, cout), fused output (P, cout)) for weights (g, opg, kk)."""
        y = np.matmul(patches, w_real.transpose(0, 2, 1).astype(np.float32))   # (g, P, opg)
        y = y.transpose(1, 0, 2).reshape(patches.shape[1], self.cout) + self.b
        return y, _ACT_FORWARD[self.spec.act](y, self.spec)

    def rel_mse(self, patches, target, q_int: np.ndarray) -> float:
        _, a = self.forward(patches, q_int * 2.0 ** -self.pos)
        return float(np.mean(np.square(a - target, dtype=np.float64)) / self.t2)

    def to_onnx_layout(self, q: np.ndarray) -> np.ndarray:
        g, geo = self.geo.group, self.geo
        return (q.reshape(g, self.opg, geo.kh, geo.kw, self.cpg).transpose(0, 1, 4, 2, 3)
                .reshape(self.cout, self.cpg, geo.kh, geo.kw))


def _h(v: np.ndarray) -> np.ndarray:
    return np.clip((1.0 / (1.0 + np.exp(-v))) * (ZETA - GAMMA) + GAMMA, 0.0, 1.0)


def _adaround(layer: _Layer, cfg: ReconConfig, rng: np.random.Generator
              ) -> tuple[np.ndarray, dict]:
    """(learned int8 weights in the layer layout, stats) for one layer."""
    lo, hi = fixpos.QMIN, fixpos.QMAX
    floor = np.floor(layer.w_int)
    rest = np.clip(layer.w_int - floor, 1e-4, 1 - 1e-4)
    v = (-np.log((ZETA - GAMMA) / (rest - GAMMA) - 1.0)).astype(np.float32)
    nearest = np.clip(fixpos.std_round(layer.w_int), lo, hi)
    floor = floor.astype(np.float32)
    held = rng.choice(layer.total, min(EVAL_POSITIONS, layer.total), replace=False)
    hp, ht = layer.patches(np.sort(held))
    before = layer.rel_mse(hp, ht, nearest)
    lam = cfg.reg_weight * max(before, 1e-12)
    scale = np.float32(2.0 ** -layer.pos)
    m1 = np.zeros_like(v)
    m2 = np.zeros_like(v)
    b1, b2 = 0.9, 0.999
    warm = int(cfg.warmup * cfg.iters)
    f32 = np.float32
    for it in range(cfg.iters):
        p, t = layer.patches(rng.integers(0, layer.total, min(cfg.batch, layer.total)))
        sig = f32(1) / (f32(1) + np.exp(-v))
        raw = sig * f32(ZETA - GAMMA) + f32(GAMMA)
        h = np.clip(raw, f32(0), f32(1))
        wq = floor + h
        pre, a = layer.forward(p, np.clip(wq, lo, hi) * scale)
        g_a = f32(2.0 / (a.size * layer.t2)) * (a - t)
        g_pre = g_a * bias_correction.act_derivative(layer.spec, pre)
        g_pre = g_pre.reshape(len(t), layer.geo.group, layer.opg).transpose(1, 2, 0)
        g_h = np.matmul(g_pre, p) * scale                              # (g, opg, kk)
        g_h *= (wq >= lo) & (wq <= hi)
        if it >= warm:
            frac = (it - warm) / max(1, cfg.iters - warm)
            beta = cfg.beta[0] + (cfg.beta[1] - cfg.beta[0]) * frac
            d = f32(2) * h - f32(1)
            g_h += f32(2 * beta * lam / h.size) * np.abs(d) ** f32(beta - 1.0) * np.sign(d)
        g_h *= ((raw > 0) & (raw < 1)) * (sig * (f32(1) - sig) * f32(ZETA - GAMMA))
        m1 = f32(b1) * m1 + f32(1 - b1) * g_h
        m2 = f32(b2) * m2 + f32(1 - b2) * (g_h * g_h)
        v -= (f32(cfg.lr / (1 - b1 ** (it + 1))) * m1
              / (np.sqrt(m2 * f32(1 / (1 - b2 ** (it + 1)))) + f32(1e-8)))
    q = np.clip(floor + (_h(v) >= 0.5), lo, hi)
    after = layer.rel_mse(hp, ht, q)
    return q, {"local_rel_mse_before": before, "local_rel_mse_after": after,
               "changed_weights": int(np.count_nonzero(q != nearest)),
               "weights": int(q.size)}


def _levels(model, convs) -> list[list]:
    depth = bias_correction.conv_depths(model, convs)
    out: dict[int, list] = {}
    for c in convs:
        out.setdefault(depth[c.node], []).append(c)
    return [out[d] for d in sorted(out)]


def _write_weight(model: onnx.ModelProto, name: str, w: np.ndarray) -> None:
    init = next(t for t in model.graph.initializer if t.name == name)
    init.CopyFrom(numpy_helper.from_array(w.astype(np.float32), name))


class _Run:
    """The state of one reconstruction: the float model being rewritten (``out``), the
    current end-to-end error, the per-layer records and the seconds by step."""

    def __init__(self, model, pos, build, feeds, make_runner, score, cfg):
        self.model, self.pos, self.build, self.feeds = model, pos, build, feeds
        self.make_runner, self.score, self.cfg = make_runner, score, cfg
        self.out = onnx.ModelProto()
        self.out.CopyFrom(model)
        self.inits = initializer_map(model.graph)
        self.nodes = {n.name: n for n in model.graph.node}
        self.layers: dict[str, dict] = {}
        self.spent = {"collect": 0.0, "optimize": 0.0, "score": 0.0}
        self.rng = np.random.default_rng(cfg.seed)
        self.err = self.timed("score", score, self.out) if score is not None else None

    def timed(self, what, fn, *args):
        t = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self.spent[what] += time.perf_counter() - t

    def level(self, convs) -> None:
        """Collect one level's quantized inputs and float targets, then each conv."""
        qm, _ = self.timed("collect", self.build, self.out)
        qnodes = {n.name: n for n in qm.graph.node}
        taps = [qnodes[c.node].input[0] for c in convs]
        xq = self.timed("collect", _stack, qm, list(dict.fromkeys(taps)), self.feeds,
                        self.make_runner)
        del qm
        tg = self.timed("collect", _stack, self.model,
                        list(dict.fromkeys(c.qpoint for c in convs)), self.feeds,
                        self.make_runner)
        for c, tap in zip(convs, taps):
            self.conv(c, xq[tap], tg[c.qpoint])

    def conv(self, c, xq, target) -> None:
        """Learn one conv's rounding; write it into ``out`` if the checks keep it."""
        w = numpy_helper.to_array(self.inits[c.weight])
        b = numpy_helper.to_array(self.inits[c.bias]) if c.bias else None
        p = self.pos.weight[c.node]
        layer = _Layer(c, _geometry(self.nodes[c.node], w), w, b, p, xq, target)
        q, st = self.timed("optimize", _adaround, layer, self.cfg,
                           np.random.default_rng(self.rng.integers(2 ** 63)))
        rec = self.layers[c.node] = {"iterations": self.cfg.iters, **st}
        if st["local_rel_mse_after"] >= st["local_rel_mse_before"]:
            rec.update(kept=False, reason="no local gain")
            return
        qw = layer.to_onnx_layout(q)
        w_new = (qw * 2.0 ** -p).astype(np.float32)
        if not np.array_equal(fixpos.quantize_weight(w_new, p), qw.astype(np.int8)):
            raise LscInternalError(f"reconstruction: {c.node}'s weights are not int8 at "
                                   f"position {p}")
        _write_weight(self.out, c.weight, w_new)
        if self.score is None:
            rec.update(kept=True, reason=None)
            return
        e = self.timed("score", self.score, self.out)
        rec.update(error_before=self.err, error_after=e)
        if e <= self.err:
            rec.update(kept=True, reason=None)
            self.err = e
        else:
            rec.update(kept=False, reason="end-to-end error rose")
            _write_weight(self.out, c.weight, w)


def reconstruct(model: onnx.ModelProto, plan, pos, build: Callable, feeds: Callable,
                make_runner: Callable, score: Callable | None, cfg: ReconConfig,
                say: Callable[[str], None] = lambda _m: None) -> tuple[onnx.ModelProto, dict]:
    """(float model with the learned weights ``q · 2^-p`` written in, report section).

    ``build(float_model) -> (qdq model, info)`` at the fixed positions ``pos``;
    ``feeds()`` iterates the calibration feeds; ``make_runner(model, names) -> run(feed)``;
    ``score(float_model) -> error`` the end-to-end output error of the shipped model built
    from it on held-out images (None: no selective update, only the local check)."""
    t0 = time.perf_counter()
    run = _Run(model, pos, build, feeds, make_runner, score, cfg)
    uses: dict[str, int] = {}
    for n in model.graph.node:
        for t in n.input:
            uses[t] = uses.get(t, 0) + 1
    todo = []
    for c in plan.convs:
        why = _skip_reason(c, run.nodes[c.node], run.inits, uses)
        if why:
            run.layers[c.node] = {"kept": False, "reason": why}
        else:
            todo.append(c)
    err0 = run.err
    for level in _levels(model, todo):
        run.level(level)
        say(f"quantization: reconstruction level of {len(level)} conv(s) done, "
            f"error {run.err if run.err is None else round(run.err, 5)}")
    layers = run.layers
    section = {"enabled": True, "method": "adaround", "iters": cfg.iters, "batch": cfg.batch,
               "lr": cfg.lr, "reg_weight": cfg.reg_weight, "beta": list(cfg.beta),
               "warmup": cfg.warmup, "seed": cfg.seed,
               "selective": "end-to-end output error on the held-out images, shipped model"
                            if score is not None else None,
               "error_before": err0, "error_after": run.err,
               "kept": sum(1 for r in layers.values() if r.get("kept")),
               "declined": sum(1 for c in todo if not layers[c.node]["kept"]),
               "skipped": len(plan.convs) - len(todo),
               "layers": {c.node: layers[c.node] for c in plan.convs},
               "seconds": round(time.perf_counter() - t0, 3),
               "seconds_by_step": {k: round(v, 3) for k, v in run.spent.items()}}
    return run.out, section
