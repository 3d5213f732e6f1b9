"""Block-wise reconstruction after SiLU → HardSwish: refit the convs so the rewritten model
matches the original one, label-free (the original model is the teacher).

``silu-to-hardswish`` calls ``reconstruct`` (when ``silu_reconstruct`` is on, or ``auto`` and
the measured fidelity is below the threshold; docs/passes.md). Numpy only (no torch).

Units, in the rewritten model (``find_units``):

- ``HardSwish`` ("act") units: a Conv whose output is read only by a HardSwish the rewrite
  created; fitted so that ``hardswish(W'·x' + b')`` matches the teacher's ``silu(W·x + b)``
  (the SiLU output, which keeps its tensor name through the rewrite);
- ``linear`` units: a Conv that reads a created HardSwish's output through ops that do not
  mix positions into something else (MaxPool, AveragePool, GlobalAveragePool, Resize, Add,
  Mul, Identity, Concat, Split, and the elementwise activations Relu, Clip, HardSigmoid,
  Sigmoid, LeakyRelu) and is no act unit (YOLOv8's head convs that make the box
  distribution, the class logits and the mask coefficients); fitted so that its output
  matches the teacher's output of the same conv. Where every channel of its output ends in
  a Sigmoid through Concat / Reshape / Split (``_reaches_sigmoid_only``: the class-score
  convs), the unit is a ``Sigmoid`` one, fitted on the sigmoid of both. A conv behind a
  Reshape, Transpose or Softmax (the DFL decode) is no unit: it is part of a fixed decode.

Skipped (with the reason): 1-D / 3-D convs, ``auto_pad`` other than VALID / NOTSET, a
weight that is no initializer or is shared with another node.

Order. Units are grouped into levels (``activation_stats.levels``: units of one level do
not feed each other) and fitted level by level: the inputs ``x'`` of a level's convs come
from the rewritten model with every earlier level's refit written in (one forward per level
of the sub-model that computes them, ``_cut``), so each conv also corrects the drift
upstream of it. The targets come from one run of the teacher before the first level.

Data, per unit and fitting image: ``positions`` output positions drawn without replacement
by ``numpy.random.default_rng((seed, unit, image))``; every ``held_every``-th fitting image
is held back (with fewer images the last one; one image: its positions split 2:1). Only the
receptive-field patches ``x'`` at those positions (an im2col of the sampled positions, zero
padding as the conv pads) and the teacher's outputs there are kept.

Fit, per unit (parameters ``θ = [W; b]`` per output channel, patches with a column of
ones), two candidates from the current weights ``θ₀``:

- ``affine``: ``θ = [a·W₀; a·b₀ + c]``, per output channel the scale and shift of the current
  pre-activation (Gauss-Newton, 2×2 solves);
- ``full``: minimize ``Σ_p (f(x_p·θ) − t_p)² + λ‖W − W₀‖²`` (the bias not penalized;
  ``λ = rho · Σ_p ‖x_p‖² / K``, K the patch length). Linear: one ridge solve. Otherwise
  ``gn_iters`` Gauss–Newton steps, each solving ``(Xᵀ diag(f′(z)²) X + Λ) Δ = Xᵀ (f′(z) ⊙ (t −
  f(z))) − Λ(θ − θ₀)`` for every output channel at once by ``cg_iters`` steps of
  Jacobi-preconditioned conjugate gradients, then taking, per output channel, the best of
  the steps 1, ½, ¼ of Δ and no step on the objective.

Slopes. For an act unit whose activation reaches only convs that are units, through
scale-transparent ops (``scale_sinks``, from the pass), the candidates fit ``α·t`` from
``α·θ₀`` instead, α per channel from ``slopes`` chosen on the teacher's pre-activations
(``best_slopes``: ``hardswish(α z)/α`` is much closer to ``silu(z)`` than ``hardswish(z)`` for
small |z|); when written, 1/α is divided out of the consumers' input-channel weights
(exact) before they are refitted.

Keep rule: the candidate with the lower relative MSE on the held-back images (in the
teacher's units) is written only if that error is at least ``min_gain`` (relative) below
the current weights'.

Determinism: fixed seeds, fixed loop orders and numpy's float32/float64 matmuls; the same
inputs give the same bytes (the fits run with numpy's BLAS on one thread,
``lsc.ir.blas.one_blas_thread``, so the sums' order does not depend on the core count).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnx
from onnx import helper, numpy_helper

from lsc.ir.blas import one_blas_thread
from lsc.ir.conv_patches import (ConvGeometry, conv_geometry, onnx_layout, padded, patches,
                                 weight_layout)
from lsc.ir.graph import attr, remove_unused_initializers, value_shapes
from lsc.passes import activation_stats as st
from lsc.passes.base import GraphView

PASS_THROUGH = {"MaxPool", "AveragePool", "GlobalAveragePool", "Resize", "Add", "Mul", "Identity",
                "Concat", "Split", "Relu", "Clip", "HardSigmoid", "Sigmoid", "LeakyRelu"}


@dataclass(frozen=True)
class ReconConfig:
    positions: int = 256      # output positions per image and unit
    held_every: int = 4       # every held_every-th fitting image is held back (judges the refit)
    rho: float = 0.05         # ridge strength toward the current weights (patch energy units)
    gn_iters: int = 3         # Gauss-Newton steps per act unit
    cg_iters: int = 16        # conjugate-gradient steps per Gauss-Newton step
    min_gain: float = 1e-3    # relative held-back MSE drop a refit must reach to be written
    seed: int = 0
    # per-channel slopes α tried for hardswish(α·z)/α ≈ silu(z) (1: plain hardswish)
    slopes: tuple[float, ...] = tuple(round(0.8 + 0.05 * i, 2) for i in range(17))


#: the ``ReconConfig`` fields a user may set (``silu_reconstruct_<field>`` pass options) and
#: the report's ``config`` lists
OPTION_FIELDS = ("positions", "held_every", "rho", "gn_iters", "cg_iters", "min_gain", "seed")


@dataclass(frozen=True)
class Unit:
    """One conv to refit: its node name, data input, output, weight / bias initializers,
    the teacher tensor it is fitted to and its activation (``HardSwish`` or None)."""
    index: int
    conv: str
    input: str
    output: str
    weight: str
    bias: str | None
    target: str
    act: str | None
    geo: ConvGeometry


@dataclass
class UnitResult:
    unit: Unit
    kept: bool
    held_before: float
    held_after: float
    seconds: float
    level: int
    fit: str

    def to_json(self) -> dict[str, Any]:
        return {"conv": self.unit.conv, "kind": self.unit.act or "linear",
                "level": self.level, "kept": self.kept, "fit": self.fit,
                "held_rel_mse_before": self.held_before, "held_rel_mse_after": self.held_after,
                "seconds": round(self.seconds, 3)}


# ---------------------------------------------------------------------------------------
# Units


def _skip_reason(node: onnx.NodeProto, inits: dict, uses: dict[str, int]) -> str | None:
    if len(node.input) < 2 or node.input[1] not in inits:
        return "weight is not an initializer"
    if uses.get(node.input[1], 0) != 1:
        return "weight initializer shared with another node"
    if len(inits[node.input[1]].dims) != 4:
        return "not a 2-D convolution"
    if attr(node, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET", b"VALID", "VALID"):
        return "auto_pad convolution"
    if len(node.input) > 2 and node.input[2] and node.input[2] not in inits:
        return "bias is not an initializer"
    return None


def _reached_convs(view: GraphView, start: str) -> list[onnx.NodeProto]:
    """Convs reading ``start`` through PASS_THROUGH ops (as data input)."""
    found, seen, stack = [], {start}, [start]
    while stack:
        name = stack.pop()
        for user in view.consumers.get(name, []):
            if user.op_type == "Conv":
                if user.input[0] == name and not any(user is f for f in found):
                    found.append(user)
            elif user.op_type in PASS_THROUGH:
                for o in user.output:
                    if o and o not in seen:
                        seen.add(o)
                        stack.append(o)
    return found


def _reaches_sigmoid_only(view: GraphView, shapes: dict[str, tuple], tensor: str) -> bool:
    """Whether every channel of ``tensor`` (N, C, ...) ends in a Sigmoid, followed through
    Concat (channel offsets on axis 1, unchanged on others), Reshape (channels kept on axis
    1), Split on axis 1 (channel ranges) and Identity: the class-score convs of a YOLOv8
    head, whose channels are concatenated with the box ones, reshaped and split off."""
    c = shapes.get(tensor, (None, None))
    if len(c) < 2 or not isinstance(c[1], int):
        return False
    stack, hits, steps = [(tensor, 0, c[1])], 0, 0
    while stack:
        steps += 1
        name, lo, hi = stack.pop()
        users = view.consumers.get(name, [])
        if name in view.outputs or not users or steps > 1000:
            return False
        for u in users:
            axis = attr(u, "axis", 0)
            rank = len(shapes.get(u.input[0], ()))
            axis = axis + rank if axis < 0 else axis
            if u.op_type == "Sigmoid":
                hits += 1
            elif u.op_type == "Identity":
                stack.append((u.output[0], lo, hi))
            elif u.op_type == "Reshape":
                si, so = shapes.get(u.input[0], ()), shapes.get(u.output[0], ())
                if len(si) < 2 or len(so) < 2 or si[:2] != so[:2]:
                    return False
                stack.append((u.output[0], lo, hi))
            elif u.op_type == "Concat":
                off = 0
                if axis == 1:
                    for inp in u.input[:list(u.input).index(name)]:
                        ch = shapes.get(inp, (None, None))
                        if len(ch) < 2 or not isinstance(ch[1], int):
                            return False
                        off += ch[1]
                stack.append((u.output[0], lo + off, hi + off))
            elif u.op_type == "Split" and axis == 1:
                start = 0
                for out in u.output:
                    ch = shapes.get(out, (None, None))
                    if len(ch) < 2 or not isinstance(ch[1], int):
                        return False
                    a, b = max(lo, start), min(hi, start + ch[1])
                    if a < b:
                        stack.append((out, a - start, b - start))
                    start += ch[1]
            else:
                return False
    return hits > 0


def find_units(model: onnx.ModelProto, acts: list[str]) -> tuple[list[Unit], list[str]]:
    """The convs to refit (topological order) and the reasons others were skipped."""
    view = GraphView(model)
    inits = {t.name: t for t in model.graph.initializer}
    uses: dict[str, int] = {}
    for n in model.graph.node:
        for i in n.input:
            uses[i] = uses.get(i, 0) + 1
    kind: dict[str, tuple[str, str | None]] = {}      # conv output → (target, act)
    for a in acts:
        hs = view.producer.get(a)
        conv = view.producer.get(hs.input[0]) if hs is not None else None
        if conv is not None and conv.op_type == "Conv" and hs.input[0] not in view.outputs \
                and len(view.consumers.get(hs.input[0], [])) == 1:
            kind[conv.output[0]] = (a, "HardSwish")
    shapes = value_shapes(model)
    for a in acts:
        for conv in _reached_convs(view, a):
            if conv.output[0] not in kind:
                scored = _reaches_sigmoid_only(view, shapes, conv.output[0])
                kind[conv.output[0]] = (conv.output[0], "Sigmoid" if scored else None)
    units, skipped = [], []
    for node in model.graph.node:
        if node.op_type != "Conv" or node.output[0] not in kind:
            continue
        reason = _skip_reason(node, inits, uses)
        if reason:
            skipped.append(f"{node.name}: {reason}")
            continue
        target, act = kind[node.output[0]]
        w = numpy_helper.to_array(inits[node.input[1]])
        bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
        units.append(Unit(len(units), node.name, node.input[0], node.output[0], node.input[1],
                          bias, target, act, conv_geometry(node, w)))
    return units, skipped


# ---------------------------------------------------------------------------------------
# Sampling


def held_image(cfg: ReconConfig, image: int, images: int) -> bool:
    """Whether fitting image ``image`` of ``images`` is held back: every ``held_every``-th,
    the last one when there are fewer, none when there is one (its positions split 2:1)."""
    if images < 2:
        return False
    if images < cfg.held_every:
        return image == images - 1
    return image % cfg.held_every == cfg.held_every - 1


def _positions(cfg: ReconConfig, unit: int, image: int, images: int, hw: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """(training, held-back) output positions of one unit on one image."""
    perm = np.random.default_rng((cfg.seed, unit, image)).permutation(hw)
    take = np.sort(perm[:cfg.positions])
    if images >= 2:
        empty = take[:0]
        return (empty, take) if held_image(cfg, image, images) else (take, empty)
    tr = (2 * len(take)) // 3 if len(take) >= 3 else len(take)       # one image: split 2:1
    return np.sort(take[:tr]), np.sort(take[tr:])


class _Data:
    """One unit's training / held-back patches and targets, appended image by image (and,
    for a unit whose output scale may change, the teacher's pre-activations ``zt``)."""

    def __init__(self):
        self.zt: list[np.ndarray] = []
        self.xt: list[np.ndarray] = []
        self.xh: list[np.ndarray] = []
        self.tt: list[np.ndarray] = []
        self.th: list[np.ndarray] = []
        self.where: list[tuple[np.ndarray, np.ndarray, int]] = []   # per image (train, held, out_w)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        xh = np.concatenate(self.xh, axis=1) if sum(a.shape[1] for a in self.xh) else None
        xt, tt = np.concatenate(self.xt, axis=1), np.concatenate(self.tt)
        if xh is None:                     # too small a map to hold anything back
            return xt, tt, xt, tt
        return xt, tt, xh, np.concatenate(self.th)


# ---------------------------------------------------------------------------------------
# Fit


def hardswish(z: np.ndarray) -> np.ndarray:
    return z * np.clip(z + 3.0, 0.0, 6.0) / 6.0


def hardswish_grad(z: np.ndarray) -> np.ndarray:
    return np.where(z < -3.0, 0.0, np.where(z > 3.0, 1.0, (2.0 * z + 3.0) / 6.0)).astype(z.dtype)


def sigmoid(z: np.ndarray) -> np.ndarray:
    return (0.5 * (1.0 + np.tanh(0.5 * z))).astype(z.dtype)


def sigmoid_grad(z: np.ndarray) -> np.ndarray:
    s = sigmoid(z)
    return s * (1.0 - s)


# the fitted unit's output function and its derivative (None: identity)
ACTS = {"HardSwish": (hardswish, hardswish_grad), "Sigmoid": (sigmoid, sigmoid_grad)}


def _f(z: np.ndarray, act: str | None) -> np.ndarray:
    return ACTS[act][0](z) if act else z


def _df(z: np.ndarray, act: str | None) -> np.ndarray:
    return ACTS[act][1](z) if act else np.ones_like(z)


def _with_ones(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones(x.shape[:2] + (1,), x.dtype)], axis=2)


def _grouped_targets(t: np.ndarray, g: int) -> np.ndarray:
    p, o = t.shape
    return np.ascontiguousarray(t.reshape(p, g, o // g).transpose(1, 0, 2))


def _forward(xa: np.ndarray, theta: np.ndarray, act: str | None) -> np.ndarray:
    return _f(np.matmul(xa, theta.astype(np.float32)), act)


def rel_mse(xa: np.ndarray, t: np.ndarray, theta: np.ndarray, act: str | None,
            slope: np.ndarray | None = None) -> float:
    """mean((f(x·θ)/α − t)²) / mean(t²) on grouped patches (with ones) and targets (α: the
    per-channel output scale, (g, 1, opg); none: 1)."""
    y = _forward(xa, theta, act).astype(np.float64)
    d = (y if slope is None else y / slope) - t
    return float(np.mean(d * d) / max(float(np.mean(np.square(t, dtype=np.float64))), 1e-30))


def _penalty(xa: np.ndarray, rho: float) -> np.ndarray:
    """Λ's diagonal per group (g, K+1): rho · Σ‖x‖² / K on the weights, ~0 on the bias."""
    k = xa.shape[2] - 1
    energy = np.einsum("gpk,gpk->g", xa[:, :, :k], xa[:, :, :k], dtype=np.float64) / max(k, 1)
    lam = rho * np.maximum(energy, 1e-12)
    out = np.repeat(lam[:, None], k + 1, axis=1)
    out[:, k] = lam * 1e-6
    return out


def _objective(xa, t, theta, theta0, lam, act) -> np.ndarray:
    """Per (group, output channel): data SSE + ridge."""
    d = _forward(xa, theta, act).astype(np.float64) - t
    return (d * d).sum(axis=1) + (lam[:, :, None] * (theta - theta0) ** 2).sum(axis=1)


def fit_linear(xa: np.ndarray, t: np.ndarray, theta0: np.ndarray, rho: float) -> np.ndarray:
    lam = _penalty(xa, rho)
    x64 = xa.astype(np.float64)
    out = np.empty_like(theta0)
    for gi in range(xa.shape[0]):
        a = x64[gi].T @ x64[gi] + np.diag(lam[gi])
        rhs = x64[gi].T @ t[gi] + lam[gi][:, None] * theta0[gi]
        try:
            out[gi] = np.linalg.solve(a, rhs)
        except np.linalg.LinAlgError:
            out[gi] = np.linalg.lstsq(a, rhs, rcond=None)[0]
    return out


def _pcg(xa, xat, j2, lam, rhs, iters: int) -> np.ndarray:
    """Solve (Xᵀ diag(j2) X + Λ) Δ = rhs for every (group, output channel) column at once."""
    lam32 = lam.astype(np.float32)[:, :, None]
    diag = np.matmul(np.square(xat), j2) + lam32
    diag = np.maximum(diag, 1e-20)
    x = np.zeros_like(rhs)
    r = rhs.copy()
    z = r / diag
    p = z.copy()
    rz = (r * z).sum(axis=1, dtype=np.float64)
    for _ in range(iters):
        ap = np.matmul(xat, np.matmul(xa, p) * j2) + lam32 * p
        pap = (p * ap).sum(axis=1, dtype=np.float64)
        alpha = np.where(pap > 0, rz / np.where(pap > 0, pap, 1.0), 0.0).astype(np.float32)
        x += alpha[:, None, :] * p
        r -= alpha[:, None, :] * ap
        z = r / diag
        rz_new = (r * z).sum(axis=1, dtype=np.float64)
        beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0).astype(np.float32)
        p = z + beta[:, None, :] * p
        rz = rz_new
    return x


def fit_act(xa: np.ndarray, t: np.ndarray, theta0: np.ndarray, cfg: ReconConfig,
            act: str = "HardSwish") -> np.ndarray:
    """Gauss-Newton on Σ(f(x·θ) − t)² + λ‖W − W₀‖² (module docstring)."""
    lam = _penalty(xa, cfg.rho)
    xat = np.ascontiguousarray(xa.transpose(0, 2, 1))
    theta = theta0.copy()
    best = _objective(xa, t, theta, theta0, lam, act)
    for _ in range(cfg.gn_iters):
        z = np.matmul(xa, theta.astype(np.float32))
        j = _df(z, act)
        res = (t - _f(z, act)).astype(np.float32)
        rhs = np.matmul(xat, j * res) - (lam[:, :, None] * (theta - theta0)).astype(np.float32)
        delta = _pcg(xa, xat, j * j, lam, rhs, cfg.cg_iters).astype(np.float64)
        step = np.zeros(theta.shape[::2])
        for s in (1.0, 0.5, 0.25):
            obj = _objective(xa, t, theta + s * delta, theta0, lam, act)
            better = obj < best
            best = np.where(better, obj, best)
            step = np.where(better, s, step)
        if not np.any(step):
            break
        theta = theta + step[:, None, :] * delta
    return theta


def fit_affine(xa: np.ndarray, t: np.ndarray, theta0: np.ndarray, act: str | None,
               iters: int = 8) -> np.ndarray:
    """θ = [a·W₀; a·b₀ + c] per output channel: the best scale a and shift c of the current
    pre-activation z₀ (2 parameters a channel, Gauss-Newton with 2×2 solves, a tiny ridge
    toward a = 1, c = 0)."""
    z0 = np.matmul(xa, theta0.astype(np.float32)).astype(np.float64)     # (g, P, opg)
    a, c = np.ones(z0.shape[::2]), np.zeros(z0.shape[::2])
    eps = 1e-6 * np.maximum((z0 * z0).sum(axis=1), 1e-12)

    def loss(a_, c_):
        z = a_[:, None, :] * z0 + c_[:, None, :]
        d = _f(z, act) - t
        return (d * d).sum(axis=1) + eps * ((a_ - 1) ** 2 + c_ ** 2)

    best = loss(a, c)
    for _ in range(iters if act else 1):
        z = a[:, None, :] * z0 + c[:, None, :]
        j = _df(z, act)
        r = t - _f(z, act)
        saa = (j * j * z0 * z0).sum(axis=1) + eps
        sac = (j * j * z0).sum(axis=1)
        scc = (j * j).sum(axis=1) + eps
        ga = (j * z0 * r).sum(axis=1) - eps * (a - 1)
        gc = (j * r).sum(axis=1) - eps * c
        det = saa * scc - sac * sac
        ok = det > 1e-30
        det = np.where(ok, det, 1.0)
        da = np.where(ok, (scc * ga - sac * gc) / det, 0.0)
        dc = np.where(ok, (saa * gc - sac * ga) / det, 0.0)
        step = np.zeros_like(a)
        for s in (1.0, 0.5, 0.25):
            obj = loss(a + s * da, c + s * dc)
            better = obj < best
            best, step = np.where(better, obj, best), np.where(better, s, step)
        if not np.any(step):
            break
        a, c = a + step * da, c + step * dc
    theta = theta0 * a[:, None, :]
    theta[:, -1, :] += c
    return theta


def best_slopes(z: np.ndarray, slopes: tuple[float, ...]) -> np.ndarray:
    """Per channel of teacher pre-activations z (P, C): the α of ``slopes`` minimizing
    Σ (hardswish(α z)/α − silu(z))² (ties: the first, so 1 wins over its neighbours only
    when listed first)."""
    z = z.astype(np.float64)
    t = z * 0.5 * (1.0 + np.tanh(0.5 * z))
    err = np.stack([((hardswish(a * z) / a - t) ** 2).sum(axis=0) for a in slopes])
    return np.asarray(slopes, np.float64)[np.argmin(err, axis=0)]


def fit_unit(data: _Data, w: np.ndarray, b: np.ndarray, unit: Unit, cfg: ReconConfig,
             scalable: bool = False
             ) -> tuple[np.ndarray, np.ndarray, float, float, str, np.ndarray | None]:
    """(W', b', held-back rel. MSE before, after, the candidate kept, the output slopes α
    or None) of one unit: the best on the held-back positions of the affine refit
    (``fit_affine``) and the full one; for a ``scalable`` unit, both fitted to α·t with
    θ₀ scaled by α (α per channel from ``best_slopes``; the consumers divide it out)."""
    g = unit.geo.group
    xt, tt, xh, th = data.arrays()
    xt, xh = _with_ones(xt), _with_ones(xh)
    tt, th = _grouped_targets(tt, g).astype(np.float64), _grouped_targets(th, g).astype(np.float64)
    if unit.act == "Sigmoid":                  # the teacher's logits → its scores
        tt, th = sigmoid(tt), sigmoid(th)
    wl = weight_layout(w.astype(np.float64), unit.geo)                  # (g, opg, K)
    theta0 = np.concatenate([wl, b.astype(np.float64).reshape(g, -1)[:, :, None]], axis=2)
    theta0 = np.ascontiguousarray(theta0.transpose(0, 2, 1))           # (g, K+1, opg)
    slope = None
    if scalable and data.zt:
        alpha = best_slopes(np.concatenate(data.zt), cfg.slopes)
        if np.any(alpha != 1.0):
            slope = _grouped_targets(alpha[None, :], g)                 # (g, 1, opg)
    cands = {"affine": (fit_affine(xt, tt, theta0, unit.act), None)}
    if slope is None:
        cands["full"] = (fit_act(xt, tt, theta0, cfg, unit.act) if unit.act
                         else fit_linear(xt, tt, theta0, cfg.rho), None)
    else:
        ts, th0 = tt * slope, theta0 * slope
        cands["affine-slope"] = (fit_affine(xt, ts, th0, unit.act), slope)
        cands["full-slope"] = (fit_act(xt, ts, th0, cfg, unit.act), slope)
    before = rel_mse(xh, th, theta0, unit.act)
    errs = {k: rel_mse(xh, th, v, unit.act, sl) for k, (v, sl) in cands.items()}
    kind = min(errs, key=lambda k: (errs[k], k))
    theta, sl = cands[kind]
    th_ = theta.transpose(0, 2, 1)                                      # (g, opg, K+1)
    w_new = onnx_layout(th_[:, :, :-1], unit.geo, w.shape[1]).astype(np.float32)
    return (w_new, th_[:, :, -1].reshape(-1).astype(np.float32), before, errs[kind], kind,
            None if sl is None else sl.transpose(0, 2, 1).reshape(-1))


# ---------------------------------------------------------------------------------------
# Driver


def _cut(model: onnx.ModelProto, outputs: list[str]) -> onnx.ModelProto:
    """The sub-model of the nodes ``outputs`` need, with ``outputs`` as its graph outputs."""
    g = model.graph
    needed = set(outputs)
    keep = []
    for node in reversed(g.node):
        if any(o in needed for o in node.output):
            keep.append(node)
            needed.update(i for i in node.input if i)
    sub = helper.make_graph(
        list(reversed(keep)), g.name, [vi for vi in g.input if vi.name in needed],
        [helper.make_tensor_value_info(o, onnx.TensorProto.FLOAT, None) for o in outputs],
        [t for t in g.initializer if t.name in needed])
    m = helper.make_model(sub, opset_imports=list(model.opset_import))
    m.ir_version = model.ir_version
    return m


def _targets(reference, units, feeds, cfg, scaled: set[int]) -> dict[int, _Data]:
    data = {u.index: _Data() for u in units}
    names = sorted({u.target for u in units} | {u.output for u in units if u.index in scaled})
    for i, values in enumerate(st.tap_runs(reference, feeds, names)):
        for u in units:
            y = np.asarray(values[u.target], np.float32)[0]
            ho, wo = int(y.shape[1]), int(y.shape[2])
            tr, he = _positions(cfg, u.index, i, len(feeds), ho * wo)
            d = data[u.index]
            d.where.append((tr, he, wo))
            for key, flat in (("tt", tr), ("th", he)):
                oy, ox = np.divmod(flat, wo)
                getattr(d, key).append(np.ascontiguousarray(y[:, oy, ox].T))
            if u.index in scaled:
                z = np.asarray(values[u.output], np.float32)[0]
                oy, ox = np.divmod(tr, wo)
                d.zt.append(np.ascontiguousarray(z[:, oy, ox].T))
    return data


def _write(model: onnx.ModelProto, node: onnx.NodeProto, w: np.ndarray, b: np.ndarray,
           taken: set[str]) -> None:
    names = []
    for role, value in (("weight", w), ("bias", b)):
        base = f"{node.name or node.output[0]}_{role}_silu_recon"
        name, k = base, 1
        while name in taken:
            name, k = f"{base}_{k}", k + 1
        taken.add(name)
        model.graph.initializer.append(numpy_helper.from_array(value, name))
        names.append(name)
    while len(node.input) < 3:
        node.input.append("")
    node.input[1], node.input[2] = names


def _divide_inputs(model: onnx.ModelProto, conv: onnx.NodeProto, segs, alpha: np.ndarray,
                   taken: set[str]) -> None:
    """Divide ``conv``'s weights on the input channels that carry the scaled activation
    (``segs``: (activation channel, conv input channel, count)) by its slopes α."""
    inits = {t.name: t for t in model.graph.initializer}
    w = numpy_helper.to_array(inits[conv.input[1]]).copy()
    cpg = w.shape[1]
    group = int(attr(conv, "group", 1) or 1)
    opg = w.shape[0] // group
    for src, dst, n in segs:
        for k in range(n):
            c = dst + k
            gi = c // cpg
            w[gi * opg:(gi + 1) * opg, c % cpg] /= np.float32(alpha[src + k])
    b = (numpy_helper.to_array(inits[conv.input[2]]) if len(conv.input) > 2 and conv.input[2]
         else np.zeros(w.shape[0], np.float32))
    _write(model, conv, w, b, taken)


def reconstruct(reference: onnx.ModelProto, model: onnx.ModelProto, acts: list[str],
                feeds: list[dict[str, np.ndarray]], cfg: ReconConfig = ReconConfig(),
                scale_sinks: dict[str, list] | None = None
                ) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """Refit the units of ``model`` (the rewritten model; ``acts`` its created HardSwish
    outputs) against ``reference`` (the original) on ``feeds``. Returns the refitted copy
    and stats (``units``: per conv before/after held-back error and whether it was kept).

    ``scale_sinks``: per activation, the (conv name, channel segments) its every path
    reaches through scale-transparent ops; where all those convs are units too, the
    activation's producer may fit ``hardswish(α·z)/α`` (``best_slopes``) and the slopes are
    divided out of the consumers' weights (exact) before their own refit."""
    start = time.perf_counter()
    work = st.copy_model(model)
    units, skipped = find_units(work, acts)
    info: dict[str, Any] = {"units": [], "skipped": skipped[:20],
                            "config": {k: getattr(cfg, k) for k in OPTION_FIELDS}}
    if not units or not feeds:
        info.update(levels=0, convs_changed=[], seconds=round(time.perf_counter() - start, 3))
        return work, info
    unit_convs = {u.conv for u in units}
    sinks = {u.index: (scale_sinks or {})[u.target] for u in units
             if u.act == "HardSwish" and u.target in (scale_sinks or {})
             and all(c in unit_convs for c, _ in (scale_sinks or {})[u.target])}
    data = _targets(reference, units, feeds, cfg, set(sinks))
    level = st.levels(work, [u.output for u in units])
    by_level: dict[int, list[Unit]] = {}
    for u in units:
        by_level.setdefault(level[u.output], []).append(u)
    taken = {t.name for t in work.graph.initializer}
    results: list[UnitResult] = []
    for lv in sorted(by_level):
        group = by_level[lv]
        inputs = sorted({u.input for u in group})
        for i, values in enumerate(st.tap_runs(_cut(work, inputs), feeds, inputs)):
            xps: dict[tuple, np.ndarray] = {}     # one padded map per input and pads
            for u in group:
                d = data[u.index]
                tr, he, wo = d.where[i]
                key = (u.input, u.geo.pads)
                if key not in xps:
                    xps[key] = padded(values[u.input], u.geo)
                d.xt.append(patches(xps[key], u.geo, tr, wo))
                d.xh.append(patches(xps[key], u.geo, he, wo))
            del xps
        nodes = {n.name: n for n in work.graph.node if n.name in {u.conv for u in group}}
        inits = {t.name: t for t in work.graph.initializer}
        for u in group:
            t0 = time.perf_counter()
            node = nodes[u.conv]
            w = numpy_helper.to_array(inits[node.input[1]])
            b = (numpy_helper.to_array(inits[node.input[2]]) if len(node.input) > 2 and node.input[2]
                 else np.zeros(w.shape[0], np.float32))
            with one_blas_thread():
                w_new, b_new, before, after, kind, alpha = fit_unit(data.pop(u.index), w, b, u, cfg,
                                                                    u.index in sinks)
            kept = bool(np.isfinite(after) and after < before * (1.0 - cfg.min_gain))
            if kept:
                _write(work, node, w_new, b_new, taken)
                if alpha is not None:
                    by_name = {n.name: n for n in work.graph.node}
                    for conv, segs in sinks[u.index]:
                        _divide_inputs(work, by_name[conv], segs, alpha, taken)
            results.append(UnitResult(u, kept, before, after, time.perf_counter() - t0, lv, kind))
    remove_unused_initializers(work.graph)
    info["units"] = [r.to_json() for r in results]
    info["levels"] = len(by_level)
    info["convs_changed"] = [r.unit.conv for r in results if r.kept]
    info["slope_units"] = sum(1 for r in results if r.kept and r.fit.endswith("-slope"))
    info["seconds"] = round(time.perf_counter() - start, 3)
    return work, info
