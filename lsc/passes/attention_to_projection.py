"""attention-to-projection: softmax self-attention (YOLO11 C2PSA) → a fitted DPU-legal projection.

Legalizing (changes semantics). The DPU has no engine for Softmax, Transpose or a MatMul of
two activations, and YOLO11's ``Attention`` (ultralytics ``C2PSA`` → ``PSABlock``) splits the
graph around them: a DPU→CPU→DPU round trip at the P5 level (docs/passes.md).

Pattern (``Attention.forward`` as ``torch.onnx.export`` / ``yolo export format=onnx`` writes
it, static shapes)::

    qkv  = Conv(x)                                   (N, nh·(2kd + hd), H, W)
    r    = Reshape(qkv, (N, nh, 2kd + hd, P))        P = H·W
    q, k, v = Split(r, axis 2, [kd, kd, hd])         (any order of the three outputs)
    s    = Softmax(MatMul(Transpose(q), k) [· or / a scalar constant], axis -1)
    o    = Reshape(MatMul(v, Transpose(s)), (N, C, H, W))        C = nh·hd
    y    = Add(o, pe(Reshape(v, (N, C, H, W))))      pe: a depthwise Conv (group C)

with both Transposes swapping the last two axes; y (read by ``proj``) keeps its name. Near
misses (``--debug``) name what differs: another Softmax axis, a missing Transpose, a Split
not on axis 2 or of another tensor, an intermediate read elsewhere, no depthwise ``pe``...
With a support oracle that runs every node of the block, the block is left alone.

Replacement. The mixing ``o = M(v)`` is the only non-linear, non-DPU part: per head h and
pixel n, ``o_h[:, n] = Σ_m A_h[n, m] v_h[:, m]`` with each row of A a probability vector
(softmax). Its two extremes are linear in v: attention on the pixel itself gives o = v,
uniform attention gives o = mean_m v (the global average, broadcast). The replacement
spans both and everything linear between them, with DPU ops only:

    v′ = Conv(x; rows of qkv's weight and bias that make v)       (1×1, exact: v′ = v)
    o  ≈ Conv1x1_W(v′) + Resize_nearest(Conv1x1_{U,d}(GlobalAveragePool(v′)), (1, 1, H, W))
    y  = o + pe(v′)

W (C × C) mixes channels per pixel, U (C × C) and d (C) give the image-level term, broadcast
back by a nearest Resize with integer factors (H, W) (``asymmetric`` / ``floor``: every
pixel copies the one input pixel). q, k, the Split, both MatMuls, the Softmax, the
Transposes and the Reshapes go; qkv is replaced by v′ (the q/k rows are no longer needed).

Fit (closed form, label-free). On the fitting feeds, from the unmodified model: per image i
the features ``X_i = [V_i, 1·m_iᵀ, 1]`` (P × (2C + 1), V_i the P × C pixels of v, m_i their
mean) and targets ``T_i`` (P × C pixels of o). Per-image Grams ``G_i = X_iᵀX_i`` and
``c_i = X_iᵀT_i`` are summed (memory flat in the number of feeds), and

    B = (Σ G_i + Λ)⁻¹ (Σ c_i + Λ B₀),     Λ = diag(λ_W·1_C, λ_U·1_C, 0),     B = [Wᵀ; Uᵀ; dᵀ]

(the intercept is not penalized). λ_W = ρ_W · s_W, λ_U = ρ_U · s_U, s the centered energy
per feature of each block (Σ over samples of the squared deviation, / C); B₀, what the ridge
shrinks towards, is zero, uniform attention (U = I) or attention on the pixel itself (W = I).
m is constant over an image, so the U block is identified by variation between images only
(N − 1 directions for C unknowns with N images). (ρ_W, ρ_U, B₀) ∈ RHO × RHO × priors are
chosen by exact leave-one-image-out cross validation on the same Grams (N ≥ 3; else
ρ = (1e-2, 1) and the uniform prior); the out-of-fold error of image j is
``Σ T_j² − 2 tr(Bᵀc_j) + tr(BᵀG_jB)``, and one factorization per (ρ, fold) serves the
three priors. Cost: O(N P C²) for the Grams and O(|RHO|² N C³) for the solves, whatever the
attention's O(P²).

Fidelity (the PassManager also records every output). Measured on held-out feeds, the
ones after the fitting ones (``activation_stats.fit_and_holdout``; when the source has
fewer than 2n feeds, the ones it has are halved): the block's ``y`` in context (R², rel.
L2), every model output, and, where the outputs look like a YOLOv8 export (segmentation
or detection, ``lsc.passes.fidelity.yolo_layout``), per head branch: ``box`` (rows 0-3),
``cls`` (the nc sigmoid scores), ``mask_coef`` (nm rows) and ``proto`` (cosine, rel. L2,
R² around the branch mean). Task level (``lsc.passes.fidelity.DetectionAgreement``): both
models' outputs decoded (conf 0.25, NMS IoU 0.7), detections matched greedily by box IoU ≥
0.5 with the same class: counts, agreement F1 (2·matched / (n_ref + n_new)), mean box IoU
and mean mask IoU of the matched pairs.

Threshold. ``ctx.options['attention_projection_min_cosine']`` (default
``DEFAULT_MIN_COSINE`` = 0.99): the rewrite is kept only when the smallest cosine over the
branches (over every output when there are no branches) on the held-out feeds (the fitting
ones when there are none) reaches it; otherwise the pass returns the model unchanged and
its stats say what the rewrite would buy (DPU subgraphs and mid fallbacks, from
partitioning both models with the context's oracle) and the fidelity it measured; the same
sentence is in ``stats['fallback_notes']``, which the fallback report prints. A value ≤ -1
always applies, > 1 never does. The rewrite is also dropped when the oracle puts any node
of the replacement on the CPU (it would buy nothing). ``attention_projection_fit_images``
(default ``ctx.fidelity_samples``) sets the number of fitting feeds.

Preconditions: default-domain opset ≥ 13 (Resize with scales, Split with a split input);
graph in topological order. Without an oracle the pass uses the ``dpu`` backend's default
target (found through the backend registry) when one is installed, else it skips the
partition figures (stats say so).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import onnx
from onnx import helper, numpy_helper

from lsc.errors import LscInputError
from lsc.ir.graph import attr, remove_unused_initializers, topological_sort, value_shapes
from lsc.passes import activation_stats as st
from lsc.passes import fidelity as fd
from lsc.passes.base import GraphView, Pass, PassContext, PassResult, infer_shapes, register

DEFAULT_MIN_COSINE = 0.99
RHO = (1e-2, 1.0, 1e2, 1e4)


@dataclass
class Block:
    """One matched attention block (nodes of the model it was matched in)."""
    name: str
    softmax: onnx.NodeProto
    qkv: onnx.NodeProto
    add: onnx.NodeProto
    pe: onnx.NodeProto
    removed: list[onnx.NodeProto]          # every node the rewrite deletes (qkv and add included)
    v_in: str                              # Reshape(v) → pe input (N, C, H, W): the fit's features
    o: str                                 # Reshape(MatMul(v, attnᵀ)) (N, C, H, W): the fit's target
    v_rows: np.ndarray                     # qkv output channels that make v, in (head, j) order
    channels: int
    heads: int
    key_dim: int
    head_dim: int
    hw: tuple[int, int]
    params: dict[str, np.ndarray] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def output(self) -> str:
        return self.add.output[0]


# ---------------------------------------------------------------------------------------
# Matching


def _single_reader(view: GraphView, t: str, op: str | None = None):
    """The one node reading ``t`` (of type ``op``), None when more or fewer, or ``t`` is an output."""
    readers = view.consumers.get(t, [])
    if len(readers) != 1 or t in view.outputs:
        return None
    if op is not None and readers[0].op_type != op:
        return None
    return readers[0]


def _swaps_last_two(node: onnx.NodeProto) -> bool:
    return node.op_type == "Transpose" and list(attr(node, "perm", []) or []) == [0, 1, 3, 2]


def _scalar(view: GraphView, name: str) -> float | None:
    c = view.const(name)
    return float(c.ravel()[0]) if c is not None and c.size == 1 else None


def match_block(sm: onnx.NodeProto, view: GraphView, shapes: dict[str, tuple]):
    """A ``Block``, a near-miss reason (str), or None when ``sm`` is no Softmax."""
    if sm.op_type != "Softmax" or sm.domain not in ("", "ai.onnx"):
        return None
    s_shape = shapes.get(sm.input[0])
    if s_shape is None or len(s_shape) != 4 or any(d is None for d in s_shape):
        return "Softmax input has no static 4-D shape"
    if attr(sm, "axis", -1) % 4 != 3:
        return "Softmax is not over the last axis"
    removed = [sm]
    p = view.producer.get(sm.input[0])
    if p is not None and p.op_type in ("Mul", "Div") and len(p.input) == 2:
        const = [i for i in p.input if _scalar(view, i) is not None]
        if len(const) != 1 or (p.op_type == "Div" and p.input[1] != const[0]):
            return f"scores scaled by {p.op_type} without one scalar constant"
        if _single_reader(view, p.output[0]) is None:
            return "the scaled scores are read elsewhere"
        removed.append(p)
        p = view.producer.get(next(i for i in p.input if i != const[0]))
    if p is None or p.op_type != "MatMul":
        return "Softmax does not read MatMul(qᵀ, k)"
    mm1 = p
    if _single_reader(view, mm1.output[0]) is None:
        return "the scores are read elsewhere"
    t1 = view.producer.get(mm1.input[0])
    if t1 is None or not _swaps_last_two(t1) or _single_reader(view, t1.output[0]) is None:
        return "the scores' first operand is not Transpose(q) (perm 0,1,3,2)"
    removed += [mm1, t1]
    t2 = _single_reader(view, sm.output[0], "Transpose")
    if t2 is None or not _swaps_last_two(t2):
        return "the attention is not read once by Transpose(perm 0,1,3,2)"
    mm2 = _single_reader(view, t2.output[0], "MatMul")
    if mm2 is None or mm2.input[1] != t2.output[0]:
        return "Transpose(attention) is not the second operand of one MatMul(v, ·)"
    removed += [t2, mm2]
    q, k, v = t1.input[0], mm1.input[1], mm2.input[0]
    split = view.producer.get(q)
    if split is None or split.op_type != "Split" or view.producer.get(k) is not split \
            or view.producer.get(v) is not split or len(split.output) != 3 or len({q, k, v}) != 3:
        return "q, k and v are not the three outputs of one Split"
    if attr(split, "axis", 0) % 4 != 2:
        return "the Split is not on axis 2 (channels within a head)"
    if _single_reader(view, q) is None or _single_reader(view, k) is None:
        return "q or k is read elsewhere"
    r = view.producer.get(split.input[0])
    if r is None or r.op_type != "Reshape" or _single_reader(view, r.output[0]) is None:
        return "the Split does not read a Reshape of the qkv convolution"
    qkv = view.producer.get(r.input[0])
    if qkv is None or qkv.op_type != "Conv" or attr(qkv, "group", 1) != 1 \
            or _single_reader(view, qkv.output[0]) is None:
        return "the Reshape does not read a (group 1) Conv read only by it"
    removed += [split, r]
    # o = Reshape(mm2) → Add ← pe(Reshape(v))
    r1 = _single_reader(view, mm2.output[0], "Reshape")
    if r1 is None:
        return "MatMul(v, attentionᵀ) is not read once by a Reshape"
    add = _single_reader(view, r1.output[0], "Add")
    if add is None:
        return "the attention output is not read once by an Add"
    other = add.input[1] if add.input[0] == r1.output[0] else add.input[0]
    pe = view.producer.get(other)
    readers_v = view.consumers.get(v, [])
    r2 = next((n for n in readers_v if n.op_type == "Reshape"), None)
    if len(readers_v) != 2 or r2 is None or v in view.outputs:
        return "v is not read by exactly the MatMul and one Reshape"
    if pe is None or pe.op_type != "Conv" or pe.input[0] != r2.output[0] \
            or _single_reader(view, r2.output[0]) is None:
        return "the Add's other operand is not a Conv (pe) of Reshape(v)"
    xs, qs, vs, os_, rs = (shapes.get(t) for t in (qkv.input[0], qkv.output[0], v, r1.output[0],
                                                 r.output[0]))
    if any(s is None or any(d is None for d in s) for s in (xs, qs, vs, os_, rs)):
        return "shapes are not static"
    n_img, c, h, w = os_
    heads, hd, P = vs[1], vs[2], vs[3]
    if len(os_) != 4 or c != heads * hd or P != h * w or shapes.get(r2.output[0]) != os_ \
            or shapes.get(add.output[0]) != os_ or attr(pe, "group", 1) != c:
        return f"shapes do not match an attention over (N, {c}, {h}, {w}) with a depthwise pe"
    if len(rs) != 4 or rs[1] != heads or qs[1] != rs[1] * rs[2] or tuple(qs[2:]) != (h, w):
        return "the qkv Reshape is not (N, heads, per-head channels, H·W)"
    if add.output[0] in view.outputs:
        return "the block output is a graph output"
    sizes = [shapes[o][2] for o in split.output]
    offsets = np.cumsum([0] + sizes)
    iv = list(split.output).index(v)
    per_head = rs[2]
    if sum(sizes) != per_head:
        return "the Split sizes do not add up to the per-head channels"
    v_rows = np.array([hh * per_head + offsets[iv] + j for hh in range(heads) for j in range(hd)],
                      dtype=np.int64)
    kd = shapes[q][2]
    removed += [r1, r2, qkv, add]
    base = sm.name.rsplit("/", 1)[0] if "/" in sm.name else (sm.name or sm.output[0])
    return Block(base, sm, qkv, add, pe, removed, r2.output[0], r1.output[0], v_rows,
                 int(c), int(heads), int(kd), int(hd), (int(h), int(w)))


def find_blocks(model: onnx.ModelProto) -> tuple[list[Block], list[str]]:
    view = GraphView(model)
    shapes = value_shapes(model)
    blocks, misses = [], []
    for node in model.graph.node:
        m = match_block(node, view, shapes)
        if isinstance(m, str):
            misses.append(f"{node.name or node.output[0]}: {m}")
        elif m is not None:
            blocks.append(m)
    return blocks, misses


# ---------------------------------------------------------------------------------------
# Ridge fit on per-image Grams


@dataclass
class Grams:
    """Per image: G_i = X_iᵀX_i ((2C+1)²), c_i = X_iᵀT_i ((2C+1) × C), Σ T_i² per channel,
    Σ T_i per channel, and the pixel count P (float64)."""
    G: np.ndarray
    c: np.ndarray
    tt: np.ndarray
    ts: np.ndarray
    P: int

    @staticmethod
    def of(v: np.ndarray, t: np.ndarray) -> "Grams":
        n, C = v.shape[:2]
        Gs, cs, tts, tss = [], [], [], []
        for i in range(n):
            V = v[i].astype(np.float64).reshape(C, -1).T        # P × C
            T = t[i].astype(np.float64).reshape(C, -1).T
            P = V.shape[0]
            X = np.concatenate([V, np.broadcast_to(V.mean(0), V.shape), np.ones((P, 1))], axis=1)
            Gs.append(X.T @ X)
            cs.append(X.T @ T)
            tts.append((T * T).sum(0))
            tss.append(T.sum(0))
        return Grams(np.stack(Gs), np.stack(cs), np.stack(tts), np.stack(tss), P)

    @staticmethod
    def concat(parts: list["Grams"]) -> "Grams":
        return Grams(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("G", "c", "tt", "ts")),
                     parts[0].P)

    @property
    def images(self) -> int:
        return int(self.G.shape[0])

    @property
    def C(self) -> int:
        return int(self.c.shape[2])


def _penalty_scales(G: np.ndarray, C: int) -> tuple[float, float]:
    S = G[-1, -1]
    out = []
    for lo in (0, C):
        blk = G[lo:lo + C, lo:lo + C]
        s = G[lo:lo + C, -1]
        e = float(np.trace(blk) - (s @ s) / S) / C
        out.append(e if e > 1e-12 else max(float(np.trace(blk)) / C, 1.0))
    return out[0], out[1]


def priors(C: int) -> dict[str, np.ndarray]:
    """What the ridge shrinks B towards: nothing, uniform attention (o = mean v), or
    attention on the pixel itself (o = v)."""
    zero = np.zeros((2 * C + 1, C))
    uniform, identity = zero.copy(), zero.copy()
    uniform[C:2 * C] = np.eye(C)
    identity[:C] = np.eye(C)
    return {"zero": zero, "uniform": uniform, "identity": identity}


def solve(G: np.ndarray, c: np.ndarray, C: int, rho_w: float, rho_u: float,
          prior: np.ndarray | None = None) -> np.ndarray:
    """B ((2C+1) × C) minimizing Σ‖T − XB‖² + λ_W‖W − W₀‖² + λ_U‖U − U₀‖² for the summed
    G, c (B₀ = ``prior``, zero by default): B = (G + Λ)⁻¹ (c + Λ B₀)."""
    sw, su = _penalty_scales(G, C)
    lam = np.concatenate([np.full(C, rho_w * sw), np.full(C, rho_u * su), [0.0]])
    A = G + np.diag(lam)
    rhs = c if prior is None else c + lam[:, None] * prior
    try:
        return np.linalg.solve(A, rhs)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, rhs, rcond=None)[0]


def _sse(G: np.ndarray, c: np.ndarray, tt: np.ndarray, B: np.ndarray) -> float:
    return float(tt.sum() - 2.0 * np.sum(B * c) + np.sum(B * (G @ B)))


def _solve_priors(G: np.ndarray, c: np.ndarray, C: int, rho_w: float, rho_u: float,
                  pri: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``solve`` for every prior with one factorization: B(B₀) = A⁻¹c + A⁻¹ΛB₀."""
    sw, su = _penalty_scales(G, C)
    lam = np.concatenate([np.full(C, rho_w * sw), np.full(C, rho_u * su), [0.0]])
    A = G + np.diag(lam)
    names = [k for k in pri if np.any(pri[k])]
    rhs = np.concatenate([c] + [lam[:, None] * pri[k] for k in names], axis=1)
    try:
        X = np.linalg.solve(A, rhs)
    except np.linalg.LinAlgError:
        X = np.linalg.lstsq(A, rhs, rcond=None)[0]
    base = X[:, :C]
    out = {k: base for k in pri if k not in names}
    for i, k in enumerate(names, 1):
        out[k] = base + X[:, i * C:(i + 1) * C]
    return out


def choose_rho(g: Grams) -> tuple[float, float, str, dict[str, float]]:
    """(ρ_W, ρ_U, prior) by exact leave-one-image-out CV (≥ 3 images), else (1e-2, 1, 'uniform');
    with the CV rel. L2 of the best choice per prior."""
    n = g.images
    if n < 3:
        return 1e-2, 1.0, "uniform", {}
    Gs, cs = g.G.sum(0), g.c.sum(0)
    pri = priors(g.C)
    err = {(rw, ru, k): 0.0 for rw in RHO for ru in RHO for k in pri}
    for j in range(n):
        Gf, cf = Gs - g.G[j], cs - g.c[j]
        for rw in RHO:
            for ru in RHO:
                for k, B in _solve_priors(Gf, cf, g.C, rw, ru, pri).items():
                    err[(rw, ru, k)] += _sse(g.G[j], g.c[j], g.tt[j], B)
    best = min(err, key=lambda key: (err[key], list(err).index(key)))
    tot = float(g.tt.sum())
    per_prior = {k: min(v for key, v in err.items() if key[2] == k) for k in pri}
    return (*best, {k: float(np.sqrt(max(v, 0.0) / tot)) if tot > 0 else 0.0 for k, v in per_prior.items()})


def quality(g: Grams, B: np.ndarray) -> dict[str, float]:
    """R² (vs the per-channel mean of the target) and rel. L2 of X·B on the Grams' data."""
    err = max(_sse(g.G.sum(0), g.c.sum(0), g.tt, B), 0.0)
    n = g.images * g.P
    sst = float((g.tt.sum(0) - g.ts.sum(0) ** 2 / n).sum())
    tot = float(g.tt.sum())
    return {"r2": 1 - err / sst if sst > 0 else float(err == 0),
            "rel_l2": float(np.sqrt(err / tot)) if tot > 0 else float(np.sqrt(err))}


def fit_block(g: Grams) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    C = g.C
    rw, ru, pname, cv = choose_rho(g)
    pri = priors(C)
    B = solve(g.G.sum(0), g.c.sum(0), C, rw, ru, pri[pname])
    report = {"ridge_rho_w": rw, "ridge_rho_u": ru, "prior": pname, "images": g.images, "pixels": g.P,
              "cv_rel_l2_by_prior": cv, "fit": quality(g, B),
              "fit_identity": quality(g, pri["identity"]), "fit_uniform": quality(g, pri["uniform"])}
    return {"W": B[:C].T.copy(), "U": B[C:2 * C].T.copy(), "d": B[2 * C].copy()}, report


# ---------------------------------------------------------------------------------------
# Graph rewrite


def rewrite_block(model: onnx.ModelProto, block: Block) -> list[str]:
    """Replace ``block`` (matched in ``model``) by the fitted projection; → new node names."""
    g = model.graph
    view = GraphView(model)
    names = view.names
    C, (h, w) = block.channels, block.hw
    p = block.params
    base = f"{AttentionToProjection.name}/{block.name}"     # <pass>/<original block>/<role>
    qkv = block.qkv
    wq = view.const(qkv.input[1])
    bq = view.const(qkv.input[2]) if len(qkv.input) > 2 and qkv.input[2] else np.zeros(wq.shape[0], wq.dtype)
    kv, kb, kw, ku, kd, ks = (names(f"{base}/{k}") for k in
                              ("v_weight", "v_bias", "mix_weight", "pool_weight", "pool_bias", "scales"))
    g.initializer.extend([
        numpy_helper.from_array(wq[block.v_rows].astype(np.float32), kv),
        numpy_helper.from_array(bq[block.v_rows].astype(np.float32), kb),
        numpy_helper.from_array(p["W"].astype(np.float32).reshape(C, C, 1, 1), kw),
        numpy_helper.from_array(p["U"].astype(np.float32).reshape(C, C, 1, 1), ku),
        numpy_helper.from_array(p["d"].astype(np.float32), kd),
        numpy_helper.from_array(np.array([1, 1, h, w], dtype=np.float32), ks)])
    t_v, t_mix, t_pool, t_img, t_up, t_sum = (names(f"{base}/{k}_output") for k in
                                              ("v", "mix", "pool", "image", "resize", "add"))
    v_conv = helper.make_node("Conv", [qkv.input[0], kv, kb], [t_v], name=names(f"{base}/v"))
    v_conv.attribute.extend(a for a in qkv.attribute)
    new = [
        v_conv,
        helper.make_node("Conv", [t_v, kw], [t_mix], name=names(f"{base}/mix"),
                         kernel_shape=[1, 1]),
        helper.make_node("GlobalAveragePool", [t_v], [t_pool], name=names(f"{base}/pool")),
        helper.make_node("Conv", [t_pool, ku, kd], [t_img], name=names(f"{base}/image"),
                         kernel_shape=[1, 1]),
        helper.make_node("Resize", [t_img, "", ks], [t_up], name=names(f"{base}/resize"),
                         mode="nearest", coordinate_transformation_mode="asymmetric", nearest_mode="floor"),
        helper.make_node("Add", [t_mix, block.pe.output[0]], [t_sum], name=names(f"{base}/add")),
        helper.make_node("Add", [t_sum, t_up], [block.output], name=names(f"{base}/add_image")),
    ]
    block.pe.input[0] = t_v
    gone = {id(n) for n in block.removed}
    keep = [n for n in g.node if id(n) not in gone]
    del g.node[:]
    g.node.extend(keep + new)
    topological_sort(g)
    read = {i for n in g.node for i in n.input}
    consts = [n for n in g.node if n.op_type == "Constant" and n.output[0] not in read]
    for n in consts:
        g.node.remove(n)
    remove_unused_initializers(g)
    return [n.name for n in new]


def _rewrite_by_name(model: onnx.ModelProto, block: Block) -> list[str]:
    """Rewrite ``block`` (found in another copy) in ``model``, matching nodes by first output."""
    by_out = {n.output[0]: n for n in model.graph.node if n.output}
    local = Block(block.name, by_out[block.softmax.output[0]], by_out[block.qkv.output[0]],
                  by_out[block.add.output[0]], by_out[block.pe.output[0]],
                  [by_out[n.output[0]] for n in block.removed], block.v_in, block.o, block.v_rows,
                  block.channels, block.heads, block.key_dim, block.head_dim, block.hw, block.params)
    return rewrite_block(model, local)


# ---------------------------------------------------------------------------------------
# Fidelity: per output, per YOLO-seg head branch, detections


class _Session:
    """One ORT session on ``model`` with ``taps`` added to its outputs."""

    def __init__(self, model: onnx.ModelProto, taps: list[str]):
        from lsc.ir.ort import make_session, with_outputs

        self.outputs = [o.name for o in model.graph.output]
        self.names = self.outputs + [t for t in taps if t not in self.outputs]
        self.sess = make_session(with_outputs(model, self.names))

    def __call__(self, feed) -> dict[str, np.ndarray]:
        return dict(zip(self.names, self.sess.run(self.names, feed)))


class _BlockError:
    """Streaming R² (vs the per-channel mean) and rel. L2 of a block output (N, C, H, W)."""

    def __init__(self):
        self.sse = self.tt = 0.0
        self.n = 0
        self.ch: np.ndarray | float = 0.0

    def add(self, ref: np.ndarray, new: np.ndarray) -> None:
        t, y = np.asarray(ref, np.float64), np.asarray(new, np.float64)
        self.sse += float(((y - t) ** 2).sum())
        self.tt += float((t * t).sum())
        self.ch = self.ch + t.sum(axis=(0, 2, 3))
        self.n += t.size // t.shape[1]

    def result(self) -> dict[str, float]:
        sst = self.tt - float((np.asarray(self.ch) ** 2).sum()) / max(self.n, 1)
        return {"r2": 1 - self.sse / sst if sst > 0 else float(self.sse == 0),
                "rel_l2": float(np.sqrt(self.sse / self.tt)) if self.tt > 0 else float(np.sqrt(self.sse))}


# ---------------------------------------------------------------------------------------
# Partition figures


def _oracle(ctx: PassContext):
    if ctx.oracle is not None:
        return ctx.oracle, "context"
    try:
        from lsc.backends import registry

        backend = registry.get("dpu")
        return backend.oracle(None), "dpu backend default target (no oracle in the context)"
    except Exception as exc:  # no dpu backend installed: skip the partition figures
        return None, f"none ({type(exc).__name__}: {exc})"


def _partition_summary(model: onnx.ModelProto, oracle, watch: set[str]) -> dict[str, Any]:
    from lsc.ir.partition import Device, Position
    from lsc.passes.partition import partition

    res = partition(model, oracle)
    mids = [f for f in res.fallbacks if f.position == Position.MID]
    return {"dpu_subgraphs": res.count(Device.DPU), "mid_fallbacks": len(mids),
            "cpu_nodes_watched": sorted({f.node for f in res.fallbacks if f.node in watch}),
            "cpu_reasons": {f.node: f.reason for f in res.fallbacks if f.node in watch}}


# ---------------------------------------------------------------------------------------
# The pass


def _split(ctx: PassContext, model: onnx.ModelProto, n: int | None) -> st.FeedSplit:
    split = st.fit_and_holdout(ctx, model, n)
    if not split.holdout and len(split.fit) >= 2:   # a short source: halve what it has
        k = len(split.fit) // 2
        split = st.FeedSplit(split.fit[:k], split.fit[k:], split.source)
    return split


@register
class AttentionToProjection(Pass):
    name = "attention-to-projection"
    description = ("softmax self-attention (C2PSA) → Conv(v) + Resize(Conv(GAP(v))), fitted by ridge "
                   "on calibration activations; kept if its branch fidelity reaches the threshold")
    preserves_semantics = False
    legalizing = True
    options = {"attention_projection_min_cosine":
               "apply only if every output branch keeps cosine >= this (default 0.99; <= -1 forces)",
               "attention_projection_fit_images": "calibration images used for the fit (default: all)"}

    def requires(self, model):
        if st.default_opset(model) < 13:
            return "Resize with scales needs default-domain opset >= 13"
        return None

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        threshold = ctx.options.get("attention_projection_min_cosine", DEFAULT_MIN_COSINE)
        if isinstance(threshold, str):
            try:
                threshold = float(threshold)
            except ValueError:
                raise LscInputError(f"attention_projection_min_cosine {threshold!r}: expected a number")
        if not isinstance(threshold, (int, float)) or isinstance(threshold, bool):
            raise LscInputError(f"attention_projection_min_cosine {threshold!r}: expected a number")
        n_fit = ctx.options.get("attention_projection_fit_images")
        if isinstance(n_fit, str):
            n_fit = int(n_fit) if n_fit.strip().isdigit() else n_fit
        if n_fit is not None and (not isinstance(n_fit, int) or isinstance(n_fit, bool) or n_fit < 1):
            raise LscInputError(f"attention_projection_fit_images {n_fit!r}: expected a positive integer")
        reference = infer_shapes(st.copy_model(model))
        blocks, misses = find_blocks(reference)
        stats: dict[str, Any] = {"blocks": [], "applied": False}
        if ctx.debug and misses:
            stats["near_misses"] = misses[:20]
        oracle, oracle_desc = _oracle(ctx)
        if oracle is not None and blocks:
            from lsc.ir.context import GraphContext

            gctx = GraphContext(reference)
            runs = [b for b in blocks if not all(oracle.supports(n, gctx).ok for n in b.removed)]
            for b in blocks:
                if b not in runs:
                    misses.append(f"{b.name}: the target runs every node of the attention")
            blocks = runs
        if not blocks:
            return PassResult(model, 0, stats)
        split = _split(ctx, model, n_fit)
        ref_sess = _Session(reference, sorted({t for b in blocks for t in (b.v_in, b.o, b.output)}))
        grams: dict[str, list[Grams]] = {b.output: [] for b in blocks}
        ref_fit = []
        for feed in split.fit:
            vals = ref_sess(feed)
            for b in blocks:
                grams[b.output].append(Grams.of(vals[b.v_in], vals[b.o]))
            ref_fit.append({k: v for k, v in vals.items() if k in ref_sess.outputs or k in
                            {b.output for b in blocks}})
        work = st.copy_model(reference)
        new_nodes: list[str] = []
        for b in blocks:
            b.params, b.report = fit_block(Grams.concat(grams[b.output]))
            new_nodes += _rewrite_by_name(work, b)
        work = infer_shapes(work)
        new_sess = _Session(work, [b.output for b in blocks])
        sets = {"fit": split.fit, "holdout": split.holdout}
        layout = None
        fidelity, branch, task = {}, {}, {}
        decided_on = "holdout" if split.holdout else "fit"
        for label, feeds in sets.items():
            if not feeds:
                continue
            outs, br = fd.Agreement(), fd.Agreement()
            errs = {b.output: _BlockError() for b in blocks}
            dets = None
            for i, feed in enumerate(feeds):
                ref = ref_fit[i] if label == "fit" else ref_sess(feed)
                new = new_sess(feed)
                ref_o = {k: ref[k] for k in ref_sess.outputs}
                new_o = {k: new[k] for k in ref_sess.outputs}
                hw = tuple(int(d) for d in next(iter(feed.values())).shape[2:4])
                if layout is None:
                    layout = fd.yolo_layout(ref_o, hw) or False
                for k in ref_o:
                    outs.add(k, ref_o[k], new_o[k])
                rb, nb = fd.branches(ref_o, layout or None), fd.branches(new_o, layout or None)
                for k in rb:
                    br.add(k, rb[k], nb[k])
                for b in blocks:
                    errs[b.output].add(ref[b.output], new[b.output])
                if layout and label == decided_on:     # the task figure on the deciding feeds only
                    if dets is None:
                        proto_hw = ref_o[layout.proto].shape[2:] if layout.proto else None
                        dets = fd.DetectionAgreement(layout, hw, proto_hw, ref_o[layout.output0].shape[2])
                    dets.add(ref_o, new_o)
            fidelity[label] = {k: {m: v[m] for m in ("cosine", "rel_l2")} for k, v in outs.result().items()}
            branch[label] = br.result()
            for b in blocks:
                b.report.setdefault("in_context", {})[label] = errs[b.output].result()
            if dets is not None:
                task[label] = dets.result()
        worst, cos = fd.min_cosine(branch[decided_on])
        watch = {n.name for b in blocks for n in b.removed} | set(new_nodes)
        part: dict[str, Any] = {"oracle": oracle_desc}
        on_dpu = True
        if oracle is not None:
            before, after = _partition_summary(reference, oracle, watch), _partition_summary(work, oracle, watch)
            replacement_cpu = [n for n in after["cpu_nodes_watched"] if n in set(new_nodes)]
            on_dpu = not replacement_cpu
            part.update({
                "before": {k: before[k] for k in ("dpu_subgraphs", "mid_fallbacks")},
                "after": {k: after[k] for k in ("dpu_subgraphs", "mid_fallbacks")},
                "attention_nodes_on_cpu": before["cpu_nodes_watched"],
                "dpu_subgraphs_saved": before["dpu_subgraphs"] - after["dpu_subgraphs"],
                "mid_fallbacks_removed": before["mid_fallbacks"] - after["mid_fallbacks"],
                "replacement_on_dpu": on_dpu,
                "replacement_cpu_nodes": {n: after["cpu_reasons"][n] for n in replacement_cpu}})
        apply = cos >= threshold and on_dpu
        names = ", ".join(b.name for b in blocks)
        fig = f"min branch cosine {cos:.6f} ({worst}) on {len(sets[decided_on])} {decided_on} feeds"
        if apply:
            decision = f"applied: {fig} >= {threshold:g}"
        elif not on_dpu:
            decision = "not applied: the target would run part of the replacement on the CPU"
        else:
            decision = f"not applied: {fig} < {threshold:g}"
        stats.update({
            "applied": apply, "decision": decision,
            "threshold": {"option": "attention_projection_min_cosine", "min_cosine": threshold,
                          "measured_on": decided_on},
            "fidelity_source": split.source, "fit_feeds": len(split.fit), "holdout_feeds": len(split.holdout),
            "blocks": [{"name": b.name, "output": b.output, "channels": b.channels, "heads": b.heads,
                        "key_dim": b.key_dim, "head_dim": b.head_dim, "hw": list(b.hw),
                        "nodes_replaced": [n.name for n in b.removed], **b.report} for b in blocks],
            "new_nodes": new_nodes, "fidelity": fidelity, "branch_fidelity": branch,
            "task": task or "no YOLO-seg outputs: no task-level figure", "partition": part})
        if ctx.debug and misses:
            stats["near_misses"] = misses[:20]
        if not apply:
            buys = ""
            if "dpu_subgraphs_saved" in part:
                buys = (f"; replacing it would save {part['dpu_subgraphs_saved']} DPU subgraph(s) and "
                        f"{part['mid_fallbacks_removed']} mid fallback(s)")
            stats["fallback_notes"] = [
                f"attention {names} stays on the CPU (attention-to-projection {decision}{buys}; "
                f"option attention_projection_min_cosine)"]
            stats["fallback_nodes"] = sorted(n.name for b in blocks for n in b.removed)
            return PassResult(model, 0, stats)
        stats["rewritten"] = len(blocks)
        stats["created_nodes"] = new_nodes
        return PassResult(work, len(blocks), stats)
