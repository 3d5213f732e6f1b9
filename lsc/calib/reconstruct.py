"""Layer-wise reconstruction of weight rounding under the DPU's constraints (AdaRound).

The DPU fixes a conv's weights to symmetric int8 at one per-tensor power-of-two position
``p`` (``real = q · 2^-p``, q in [-128, 127]) and its bias to int32 at ``wpos + ipos``.
With the positions already chosen (``qdq.resolve_positions``), the only freedom left in the
weights is the rounding of each ``W · 2^p``: down to ``floor`` or up to ``floor + 1``.
Nearest rounding minimizes each weight's own error, not the layer's output error; AdaRound
(Nagel et al., 2020) learns the up/down choice that minimizes the latter.

Stages. The convs are ordered by ``bias_correction.conv_depths`` (convs of one level do not
feed each other) and the levels split into ``stages`` consecutive groups. The data, over
the K calibration images (``feeds``), no labels, gathered at output positions sampled once:

- positions: per image, ``positions`` training and ``held`` held-back output positions,
  disjoint, drawn without replacement (``numpy.random.default_rng((seed, conv, image))``;
  a map with fewer pixels than both is split 2:1, one of under 3 pixels goes wholly to
  the held-back set on every third image); only the receptive-field patches at these
  positions are kept, never the whole tensors;
- target ``t``: the float layer's fused output ``act(W * x + b)`` on float inputs, for
  every conv in one pass of the float model (``ObserverChain``) before the first stage;
- inputs ``x_q``: the conv's input in the QDQ model built from the float model with every
  earlier level's learned rounding written in (quantized upstream inputs with their
  errors), one forward per level. Per stage, the stage's *frontier* (the QDQ tensors no
  change of the stage can reach and that the nodes it reaches read) is computed once,
  from the previous stage's frontier; each level's forward runs only the sub-model cut
  from the frontier to its convs' inputs (``_cut``).

Per conv:

- soft rounding ``h(V) = clip(sigmoid(V) · (ζ − γ) + γ, 0, 1)`` (rectified sigmoid,
  ζ = 1.1, γ = −0.1), ``W_soft = clip(floor(W · 2^p) + h(V), −128, 127) · 2^-p``, V
  initialized so that ``h(V)`` is the fractional part of ``W · 2^p``;
- loss ``mean((act(W_soft * x_q + b) − t)²) / mean(t²) + λ · mean(1 − |2h − 1|^β)``
  on ``batch`` of the training positions per step (a step is one matmul each way), no
  regularizer for the first ``warmup`` fraction of the steps and β annealed linearly
  from ``beta[0]`` to ``beta[1]`` after it; ``λ = reg_weight ·`` (the nearest rounding's
  own relative MSE), so the regularizer is on the scale of the error it trades against;
- gradient by hand (the loss is one matmul, a fused activation and a mean; the
  activations' derivatives are ``bias_correction.act_derivative``), Adam, numpy only:
  no optional dependency and no torch in ``lsc.calib`` (the import contract), with
  numpy's OpenBLAS held at one thread (``_one_blas_thread``); the steps' draws are seeded
  per conv from ``seed``, so the same inputs and seed give byte-identical weights (tested;
  the steps' sums no longer depend on the machine's BLAS thread count);
- the result ``q = clip(floor(W · 2^p) + [h(V) ≥ 0.5], −128, 127)``; a conv whose hard-rounded
  relative MSE on its held-back positions is not below the nearest rounding's keeps its
  nearest rounding (``reason: "no local gain"``).

Selective update, per stage: the stage's locally improved convs are kept only if the
end-to-end output error of the shipped model on the held-out evaluation images (``score``)
does not rise, else the whole stage returns to nearest rounding (``reason: "end-to-end
error rose"``) before the next stage collects its inputs. So the final error is never
above the nearest rounding's, with at most ``stages + 1`` end-to-end evaluations.

The learned integers reach every artifact unchanged: they are written into the float model
as ``W' = q · 2^-p`` (exact in float32) that ``qdq.build`` then quantizes at the same
position, and ``fixpos.quantize_weight(W', p) == q`` is checked for every conv.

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
from lsc.calib.observer_chain import ObserverChain
from lsc.errors import LscInternalError
from lsc.ir.blas import one_blas_thread as _one_blas_thread
from lsc.ir.conv_patches import (ConvGeometry, conv_geometry, onnx_layout, padded, patches,
                                 weight_layout)
from lsc.ir.graph import attr, initializer_map
from lsc.ir.progress import OFF, Progress

ZETA, GAMMA = 1.1, -0.1          # AdaRound's rectified-sigmoid stretch (Nagel et al., 2020)
DEFAULT_ITERS = 200              # gradient steps per conv (``--reconstruct-iters``)


@dataclass(frozen=True)
class ReconConfig:
    iters: int = DEFAULT_ITERS        # gradient steps per conv
    batch: int = 512                  # training positions per step
    lr: float = 2e-2                  # Adam on V
    reg_weight: float = 0.1           # λ in units of the nearest rounding's relative MSE
    beta: tuple[float, float] = (20.0, 2.0)
    warmup: float = 0.2               # fraction of steps without the regularizer
    seed: int = 0
    positions: int = 256              # training output positions per image and conv
    held: int = 128                   # held-back output positions per image and conv
    stages: int = 16                  # groups of levels: one frontier and one check each
    threads: int = 1                  # ORT intra-op threads of the float target pass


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


class _Samples:
    """One conv's gathered data: training and held-back patches (g, P, kh·kw·cin/g) and
    their targets (P, cout), appended image by image."""

    def __init__(self, index: int, geo: ConvGeometry, cfg: ReconConfig):
        self.index, self.geo, self.cfg = index, geo, cfg
        self.parts: dict[str, list] = {"xt": [], "xh": [], "tt": [], "th": []}
        self.where: list[tuple[np.ndarray, np.ndarray]] = []     # per image (train, held)
        self.out_hw = (0, 0)                                     # the output map (ho, wo)

    def _positions(self, n: int, ho: int, wo: int) -> tuple[np.ndarray, np.ndarray]:
        if n == len(self.where):
            hw = ho * wo
            tr, ho_ = self.cfg.positions, self.cfg.held
            if tr + ho_ > hw:               # a small map: split it 2:1, or the images
                tr = (2 * hw) // 3 if hw >= 3 else (0 if n % 3 == 2 else hw)
                ho_ = hw - tr
            rng = np.random.default_rng((self.cfg.seed, self.index, n))
            perm = rng.permutation(hw)
            self.where.append((np.sort(perm[:tr]), np.sort(perm[tr:tr + ho_])))
        return self.where[n]

    def add_input(self, n: int, x: np.ndarray, out_hw: tuple[int, int]) -> None:
        """Image ``n``'s input (1, C, H, W) at the sampled positions of an (ho, wo) output."""
        xp = padded(x, self.geo)
        for key, flat in zip(("xt", "xh"), self._positions(n, *out_hw)):
            self.parts[key].append(patches(xp, self.geo, flat, out_hw[1]))

    def add_target(self, n: int, y: np.ndarray) -> None:
        """Image ``n``'s float fused output (1, cout, ho, wo) at the sampled positions."""
        y = np.asarray(y, np.float32)[0]
        self.out_hw = (int(y.shape[1]), int(y.shape[2]))
        for key, flat in zip(("tt", "th"), self._positions(n, y.shape[1], y.shape[2])):
            oy, ox = np.divmod(flat, y.shape[2])
            self.parts[key].append(np.ascontiguousarray(y[:, oy, ox].T))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(train patches, train targets, held patches, held targets)."""
        p = self.parts
        return (np.concatenate(p["xt"], axis=1), np.concatenate(p["tt"], axis=0),
                np.concatenate(p["xh"], axis=1), np.concatenate(p["th"], axis=0))


class _Layer:
    """One conv's reconstruction problem: the weight layout (g, cout/g, kh·kw·cin/g) matching
    the patches, the bias, the position and the gathered samples."""

    def __init__(self, spec, geo: ConvGeometry, w, b, pos: int, samples: _Samples):
        self.spec, self.geo, self.pos = spec, geo, pos
        self.xt, self.tt, self.xh, self.th = samples.arrays()
        if not self.th.shape[0]:            # too few images of a tiny map to hold any back
            self.xh, self.th = self.xt, self.tt
        self.cout, self.cpg = int(w.shape[0]), int(w.shape[1])
        g = geo.group
        self.opg = self.cout // g
        self.w_int = weight_layout(w.astype(np.float64), geo) * 2.0 ** pos
        self.b = (np.zeros(self.cout, np.float32) if b is None else b.astype(np.float32))
        self.t2 = float(np.mean(np.square(self.tt, dtype=np.float64))) or 1.0
        self.t2_held = float(np.mean(np.square(self.th, dtype=np.float64))) or 1.0

    def forward(self, patches: np.ndarray, w_real: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pre-activation (P, cout), fused output (P, cout)) for weights (g, opg, kk)."""
        y = np.matmul(patches, w_real.transpose(0, 2, 1).astype(np.float32))   # (g, P, opg)
        y = y.transpose(1, 0, 2).reshape(patches.shape[1], self.cout) + self.b
        return y, _ACT_FORWARD[self.spec.act](y, self.spec)

    def held_rel_mse(self, q_int: np.ndarray) -> float:
        _, a = self.forward(self.xh, q_int * 2.0 ** -self.pos)
        return float(np.mean(np.square(a - self.th, dtype=np.float64)) / self.t2_held)

    def to_onnx_layout(self, q: np.ndarray) -> np.ndarray:
        return onnx_layout(q, self.geo, self.cpg)


def _h(v: np.ndarray) -> np.ndarray:
    return np.clip((1.0 / (1.0 + np.exp(-v))) * (ZETA - GAMMA) + GAMMA, 0.0, 1.0)


def _adaround(layer: _Layer, cfg: ReconConfig, rng: np.random.Generator
              ) -> tuple[np.ndarray, dict]:
    """(learned int8 weights in the layer layout, stats) for one conv."""
    lo, hi = fixpos.QMIN, fixpos.QMAX
    floor = np.floor(layer.w_int)
    rest = np.clip(layer.w_int - floor, 1e-4, 1 - 1e-4)
    v = (-np.log((ZETA - GAMMA) / (rest - GAMMA) - 1.0)).astype(np.float32)
    nearest = np.clip(fixpos.std_round(layer.w_int), lo, hi)
    floor = floor.astype(np.float32)
    before = layer.held_rel_mse(nearest)
    lam = cfg.reg_weight * max(before, 1e-12)
    scale = np.float32(2.0 ** -layer.pos)
    m1 = np.zeros_like(v)
    m2 = np.zeros_like(v)
    b1, b2 = 0.9, 0.999
    warm = int(cfg.warmup * cfg.iters)
    f32 = np.float32
    n_train = layer.tt.shape[0]
    for it in range(cfg.iters):
        idx = rng.integers(0, n_train, min(cfg.batch, n_train))
        p, t = layer.xt[:, idx], layer.tt[idx]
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
    after = layer.held_rel_mse(q)
    return q, {"local_rel_mse_before": before, "local_rel_mse_after": after,
               "changed_weights": int(np.count_nonzero(q != nearest)),
               "weights": int(q.size), "train_positions": int(n_train),
               "held_positions": int(layer.th.shape[0])}


def _stages(model, convs, count: int) -> list[list[list]]:
    """The convs by level (``conv_depths``), the levels split into ``count`` consecutive
    stages of as equal a number of levels as possible."""
    depth = bias_correction.conv_depths(model, convs)
    by: dict[int, list] = {}
    for c in convs:
        by.setdefault(depth[c.node], []).append(c)
    levels = [by[d] for d in sorted(by)]
    cuts = np.array_split(np.arange(len(levels)), max(1, min(count, len(levels))))
    return [[levels[i] for i in part] for part in cuts if len(part)]


def _frontier(qm: onnx.ModelProto, changed: set[str]) -> list[str]:
    """The non-constant tensors that no node in ``changed`` reaches and that a node it
    reaches reads (constants: initializers and what only they compute)."""
    const = {t.name for t in qm.graph.initializer}
    dirty: set[str] = set()
    out: dict[str, None] = {}
    for n in qm.graph.node:
        ins = [t for t in n.input if t]
        if all(t in const for t in ins) and n.name not in changed:
            const.update(n.output)
        elif n.name in changed or any(t in dirty for t in ins):
            dirty.update(n.output)
            out.update((t, None) for t in ins if t not in dirty and t not in const)
    return list(out)


def _cut(qm: onnx.ModelProto, inputs: list[str], outputs: list[str],
         example: dict[str, np.ndarray]) -> onnx.ModelProto:
    """A copy of ``qm`` computing ``outputs`` from the tensors ``inputs`` (graph inputs,
    typed from the values in ``example``): only the nodes between them are kept."""
    m = bias_correction.prune(qm, outputs)
    g = m.graph
    start = set(inputs)
    need = set(outputs)
    keep = []
    for n in reversed(list(g.node)):
        if any(o in need and o not in start for o in n.output):
            keep.append(n)
            need.update(t for t in n.input if t)
    keep.reverse()
    del g.node[:]
    g.node.extend(keep)
    del g.input[:]
    for t in inputs:
        if t in need:
            v = np.asarray(example[t])
            g.input.append(onnx.helper.make_tensor_value_info(
                t, onnx.helper.np_dtype_to_tensor_dtype(v.dtype), list(v.shape)))
    used = {t for n in keep for t in n.input}
    inits = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(inits)
    return m


def _write_weight(model: onnx.ModelProto, name: str, w: np.ndarray) -> None:
    init = next(t for t in model.graph.initializer if t.name == name)
    init.CopyFrom(numpy_helper.from_array(w.astype(np.float32), name))


class _Run:
    """The state of one reconstruction: the float model being rewritten (``out``), the
    current end-to-end error, the per-conv records and the seconds by step."""

    def __init__(self, model, pos, build, feeds, make_runner, score, cfg):
        self.model, self.pos, self.build, self.feeds = model, pos, build, feeds
        self.make_runner, self.score, self.cfg = make_runner, score, cfg
        self.out = onnx.ModelProto()
        self.out.CopyFrom(model)
        self.inits = initializer_map(model.graph)
        self.nodes = {n.name: n for n in model.graph.node}
        self.order = {}
        self.layers: dict[str, dict] = {}
        self.spent = {"collect": 0.0, "optimize": 0.0, "score": 0.0}
        self.scores = 0
        self.front: tuple[list[str], list[dict] | None] = ([], None)
        self.err = self.scored(self.out) if score is not None else None

    def timed(self, what, fn, *args):
        t = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self.spent[what] += time.perf_counter() - t

    def scored(self, m) -> float:
        self.scores += 1
        return self.timed("score", self.score, m)

    def weights(self, c) -> tuple[np.ndarray, np.ndarray | None]:
        w = numpy_helper.to_array(self.inits[c.weight])
        return w, (numpy_helper.to_array(self.inits[c.bias]) if c.bias else None)

    def targets(self, convs) -> dict[str, _Samples]:
        """Each conv's samples with their targets: one pass of the float model over the
        calibration images (``ObserverChain``: one segment's taps alive at a time)."""
        by_qp: dict[str, list] = {}
        for c in convs:
            by_qp.setdefault(c.qpoint, []).append(c)
        chain = ObserverChain(self.model, list(by_qp), self.cfg.threads)
        got = {c.node: _Samples(self.order[c.node], conv_geometry(self.nodes[c.node],
                                                              self.weights(c)[0]), self.cfg)
               for c in convs}
        for n, feed in enumerate(self.feeds()):
            for taps, _shared in chain.stream(feed):
                for t in list(taps):
                    y = taps.pop(t)
                    for c in by_qp.get(t, ()):
                        got[c.node].add_target(n, y)
                    del y
        return got

    def frontier(self, convs) -> None:
        """``front``: the tensors of the QDQ model that the stage's changes cannot reach
        and that nodes they reach read, with their values per calibration image, computed
        once per stage from the previous stage's frontier (whose values no later change
        reaches) and the feeds; each level's forward starts there."""
        qm, _ = self.build(self.out)
        names = _frontier(qm, {c.node for c in convs})
        prev_names, prev = self.front
        ins = [i.name for i in qm.graph.input]
        todo = [t for t in names if t not in ins and t not in prev_names]
        run, wanted, cache = None, [], []
        for n, feed in enumerate(self.feeds()):
            vals = {**feed, **(prev[n] if prev else {})}
            if n == 0 and todo:
                sub = _cut(qm, prev_names + ins, todo, vals)
                del qm
                run, wanted = self.make_runner(sub, todo), [i.name for i in sub.graph.input]
            if run is not None:
                vals.update(run({t: vals[t] for t in wanted}))
            cache.append({t: vals[t] for t in names})
        self.front = (names, cache)

    def inputs(self, level, got: dict[str, _Samples]) -> None:
        """The level's quantized inputs: one forward per calibration image of the QDQ model
        built from ``out`` as it is now, from the stage's frontier to the level's inputs."""
        qm, _ = self.build(self.out)
        qnodes = {n.name: n for n in qm.graph.node}
        taps = {c.node: qnodes[c.node].input[0] for c in level}
        names = list(dict.fromkeys(taps.values()))
        front_names, cache = self.front
        todo = [t for t in names if t not in cache[0]]
        sub = _cut(qm, front_names, todo, cache[0]) if todo else None
        del qm, qnodes
        qrun = self.make_runner(sub, todo) if todo else None
        wanted = [i.name for i in sub.graph.input] if todo else []
        for n, vals in enumerate(cache):
            xs = dict(qrun({t: vals[t] for t in wanted})) if todo else {}
            xs.update({t: vals[t] for t in names if t not in xs})
            for c in level:
                got[c.node].add_input(n, xs[taps[c.node]], got[c.node].out_hw)
            del xs

    def learn(self, c, samples: _Samples) -> np.ndarray | None:
        """The conv's learned weights ``q · 2^-p`` in ONNX layout, or None when the local
        check declines them."""
        w, b = self.weights(c)
        p = self.pos.weight[c.node]
        layer = _Layer(c, samples.geo, w, b, p, samples)
        q, st = self.timed("optimize", _adaround, layer, self.cfg,
                           np.random.default_rng((self.cfg.seed, self.order[c.node])))
        self.layers[c.node] = {"iterations": self.cfg.iters, **st}
        if st["local_rel_mse_after"] >= st["local_rel_mse_before"]:
            self.layers[c.node].update(kept=False, reason="no local gain")
            return None
        qw = layer.to_onnx_layout(q)
        w_new = (qw * 2.0 ** -p).astype(np.float32)
        if not np.array_equal(fixpos.quantize_weight(w_new, p), qw.astype(np.int8)):
            raise LscInternalError(f"reconstruction: {c.node}'s weights are not int8 at "
                                   f"position {p}")
        return w_new

    def stage(self, levels, got: dict[str, _Samples]) -> None:
        """Learn one stage's convs level by level (each level on the inputs of the model
        with the earlier levels' learned weights written in), then keep the stage if the
        end-to-end error does not rise, else restore its nearest rounding."""
        self.timed("collect", self.frontier, [c for level in levels for c in level])
        learned = []
        for level in levels:
            self.timed("collect", self.inputs, level, got)
            for c in level:
                w_new = self.learn(c, got.pop(c.node))
                if w_new is not None:
                    _write_weight(self.out, c.weight, w_new)
                    learned.append(c)
        if not learned:
            return
        e = self.scored(self.out) if self.score is not None else None
        keep = e is None or e <= self.err
        for c in learned:
            rec = self.layers[c.node]
            rec.update(kept=keep, reason=None if keep else "end-to-end error rose")
            if e is not None:
                rec.update(error_before=self.err, error_after=e)
            if not keep:
                _write_weight(self.out, c.weight, self.weights(c)[0])
        if keep and e is not None:
            self.err = e


def reconstruct(model: onnx.ModelProto, plan, pos, build: Callable, feeds: Callable,
                make_runner: Callable, score: Callable | None, cfg: ReconConfig,
                say: Callable[[str], None] = lambda _m: None, progress: Progress = OFF
                ) -> tuple[onnx.ModelProto, dict]:
    """(float model with the learned weights ``q · 2^-p`` written in, report section).

    ``build(float_model) -> (qdq model, info)`` at the fixed positions ``pos``;
    ``feeds()`` iterates the calibration feeds; ``make_runner(model, names) -> run(feed)``;
    ``score(float_model) -> error`` the end-to-end output error of the shipped model built
    from it on held-out images (None: no selective update, only the local check)."""
    with _one_blas_thread() as blas:
        return _reconstruct(model, plan, pos, build, feeds, make_runner, score, cfg, say,
                            blas, progress)


def _reconstruct(model, plan, pos, build, feeds, make_runner, score, cfg, say, blas, progress):
    t0, c0 = time.perf_counter(), time.process_time()
    run = _Run(model, pos, build, feeds, make_runner, score, cfg)
    uses: dict[str, int] = {}
    for n in model.graph.node:
        for t in n.input:
            uses[t] = uses.get(t, 0) + 1
    todo = []
    for i, c in enumerate(plan.convs):
        run.order[c.node] = i
        why = _skip_reason(c, run.nodes[c.node], run.inits, uses)
        if why:
            run.layers[c.node] = {"kept": False, "reason": why}
        else:
            todo.append(c)
    err0 = run.err
    stages = _stages(model, todo, cfg.stages)
    got = run.timed("collect", run.targets, todo)
    for k, stage in enumerate(progress(stages, total=len(stages),
                                       desc="quantization: reconstruction", unit="stage")):
        run.stage(stage, got)
        say(f"quantization: reconstruction stage {k + 1}/{len(stages)} "
            f"({sum(len(v) for v in stage)} convs) "
            f"done, error {run.err if run.err is None else round(run.err, 5)}")
    layers = run.layers
    section = {"enabled": True, "method": "adaround", "iters": cfg.iters, "batch": cfg.batch,
               "lr": cfg.lr, "reg_weight": cfg.reg_weight, "beta": list(cfg.beta),
               "warmup": cfg.warmup, "seed": cfg.seed, "positions_per_image": cfg.positions,
               "held_per_image": cfg.held, "stages": len(stages),
               "blas_threads": blas,
               "selective": "end-to-end output error on the held-out images, shipped model, "
                            "per stage" if score is not None else None,
               "error_before": err0, "error_after": run.err, "end_to_end_checks": run.scores,
               "kept": sum(1 for r in layers.values() if r.get("kept")),
               "declined": sum(1 for c in todo if not layers[c.node]["kept"]),
               "skipped": len(plan.convs) - len(todo),
               "layers": {c.node: layers[c.node] for c in plan.convs},
               "seconds": round(time.perf_counter() - t0, 3),
               "cpu_seconds": round(time.process_time() - c0, 3),
               "seconds_by_step": {k: round(v, 3) for k, v in run.spent.items()}}
    return run.out, section
