"""The calibration + quantization stage: select, observe, place positions, insert QDQ,
correct biases, optionally equalize. One entry point, ``quantize``.

Passes over the data (each a forward per image through ORT with the needed tensors added as
graph outputs; every reduction streams, see ``observers.py``). The float-model observation
passes (1, 2) use ``observer_chain.observer_session``: ORT's basic graph optimizations (constant folding,
redundant-node elimination; a fusion never removes a tensor that is a graph output, so every
tap is still produced; with BN already folded by ``lsc.passes.fold_batchnorm`` the taps are
bit-identical to the unoptimized session's, tests/calib/test_stats_speed.py, otherwise equal
up to float rounding), no CPU memory arena (each intermediate is freed after its last
reader) and no spinning of idle worker threads. Pass 2 runs it as an
``observer_chain.ObserverChain``:
consecutive sub-models of about ``SEGMENT_TAP_BYTES`` of taps each, so peak RSS is the
sessions plus one segment's taps (plus the tensors later segments read), not one image's
taps; the taps are bit-identical to the one-session ones (tests/calib/test_quantize.py).
Passes over quantized models keep optimizations off.
1. scoring (AVIS / k-center only): every pool candidate, float model, score layers only,
   plus the flat-frame forward for the positivity filter;
2. statistics: every selected image, float model: |x| histograms of all quantization
   points, per-channel means of conv outputs (for bias correction) and the AVIS score;
3. bias correction sweeps (``bias_correction.py``): selected images, quantized model;
4. evaluation: up to ``eval_samples`` held-out pool candidates (not selected; the selected
   ones when the pool has no others), float vs INT8 outputs.
With ``equalization='auto'`` and at least one equalizable pair, 2–4 run for the plain and
the equalized model and the one with the lower INT8 error on the evaluation images is
kept (equalization is kept only if it lowers the error by ≥ 1 %).

The QDQ model is written at opset ``QDQ_MAX_OPSET`` (20) at most: ONNX Runtime 1.32's default
graph optimizer breaks opset-21 QDQ graphs (its QDQ propagation moves a DequantizeLinear
forward across a CPU-side Reshape and inserts a QuantizeLinear-21 that fails type inference,
"output_dtype INT8 does not match y_zero_point type UINT8"; ORT's own quantize_static output
fails the same way), so an opset-21 quantized.onnx would load only with optimizations off.
``_write_opset`` converts the finished model down with ``onnx.version_converter`` (every
opset-21 op lsc quantizes has the same semantics at 20; ORT's unoptimized outputs are
bit-identical, tests/compiler/test_stock_ort.py).
"""

from __future__ import annotations


import dataclasses
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np
import onnx

from lsc.calib import avis, bias_correction, equalization, fixpos, qdq, selection
from lsc.calib.observer_chain import ObserverChain, observer_session
from lsc.calib.observers import AbsHistogram, ChannelMean, ErrorMeter, spatial_variance_terms
from lsc.calib.reconstruct import DEFAULT_ITERS as RECONSTRUCT_ITERS
from lsc.calib.sources import CalibSource, content_key
from lsc.errors import LscInputError
from lsc.ir.graph import weightless_skeleton
from lsc.ir.ort import make_session, with_outputs
from lsc.ir.progress import OFF, Progress

log = logging.getLogger("lsc.calib")

QDQ_MAX_OPSET = 20      # see the module doc: ORT's optimizer mis-types opset-21 QDQ graphs
#: INT8 vs FP32 mean output rel-L2 above which the compile warns that the INT8 model does not
#: keep the FP32 model's behaviour (an lsc choice: the checked-in models ship at <= 0.1; a
#: released PP-OCRv4 detector calibrated on real photographs measured 1.13, its text map
#: lost; docs/calibration.md, "Real networks and peers")
INT8_ERROR_WARNING = 0.5


@dataclass
class QuantConfig:
    method: str = "avis"              # avis | random | kcenter
    size: int = 64                    # K
    seed: int = 0
    fixpos: str = "minmse"            # minmse | nonoverflow
    bias_correction: bool = True
    bias_correction_sweeps: int = 2
    equalization: str = "auto"        # auto | on | off
    bins: int = 2048
    eval_samples: int = 8
    positivity_rel_tol: float = 1e-3
    threads: int = 0                  # ORT intra-op threads; 0 = all cores
    # Per-layer sensitivity analysis (lsc.calib.sensitivity; ``lsc compile --sensitivity``):
    # off by default, on ``sensitivity_samples`` of the held-out evaluation candidates.
    sensitivity: bool = False
    sensitivity_samples: int = 4
    # Layer-wise reconstruction of the weight rounding (lsc.calib.reconstruct, AdaRound)
    # between the fix positions and bias correction. Off here; ``lsc compile`` turns it on
    # unless ``--no-reconstruct`` (lsc.compiler.config.DEFAULT_RECONSTRUCT).
    reconstruct: bool = False
    reconstruct_iters: int = RECONSTRUCT_ITERS
    # The backend's QuantScheme.finalize: rewrites the quantized model so ORT computes the
    # backend's own arithmetic and returns entries merged into report.json ``quantization``
    # (the DPU's: the DPU-exact rewrite, ``dpu_exact`` counts and ``fix_pos``). None: plain QDQ.
    finalize: Callable[[onnx.ModelProto], tuple[onnx.ModelProto, dict]] | None = None
    # The backend's QuantScheme.act_rules (activation op type → ActPositionRule): the fix
    # positions satisfy them (qdq.resolve_positions). Empty: no activation rule.
    act_rules: Mapping[str, Any] = field(default_factory=dict)
    # Output-aware fix positions (lsc.calib.position_refine; ``lsc compile
    # --refine-positions``): ±1 per position group, scored on its consumer block.
    refine_positions: bool = False
    refine_samples: int = 4
    # DPU-exit positions scored on the CPU region's outputs (lsc.calib.exit_positions;
    # ``lsc compile --no-exit-positions`` turns it off).
    exit_positions: bool = True
    exit_samples: int = 8
    # Progress bars over the image loops (lsc.ir.progress): the caller's decision, passed in.
    progress: Progress = OFF

    def validate(self) -> None:
        if self.method not in selection.METHODS:
            raise LscInputError(f"unknown --calib-method {self.method!r} "
                                f"(known: {', '.join(selection.METHODS)})")
        if self.fixpos not in fixpos.METHODS:
            raise LscInputError(f"unknown fix-position method {self.fixpos!r}")
        if self.equalization not in ("auto", "on", "off"):
            raise LscInputError(f"equalization must be auto, on or off, got {self.equalization!r}")
        if self.size <= 0:
            raise LscInputError(f"--calib-size must be positive, got {self.size}")
        if self.reconstruct_iters <= 0:
            raise LscInputError(f"--reconstruct-iters must be positive, got "
                                f"{self.reconstruct_iters}")


@dataclass
class QuantResult:
    model: onnx.ModelProto
    report_sections: dict = field(default_factory=dict)


def _with_node_keys(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy whose node names are the partitioner's node keys (``lsc.passes.partition``):
    the name when it is non-empty and unique, else ``<name or op_type>@<first output>``."""
    from lsc.ir.partition import node_keys

    m = onnx.ModelProto()
    m.CopyFrom(model)
    for n, key in zip(m.graph.node, node_keys(list(m.graph.node))):
        n.name = key
    return m


def _infer_shapes(model: onnx.ModelProto) -> onnx.ModelProto:
    """``onnx.shape_inference.infer_shapes(model)`` for a model the caller owns, in place:
    inference runs on a copy without the large float initializers (declared as typed graph
    inputs instead; no op reads a weight's values to infer a shape), and its value_info and
    outputs are put back into ``model``. The full model is never serialized, parsed and
    copied twice over (four model-size transients)."""
    g = model.graph
    sk = weightless_skeleton(model)
    inferred = onnx.shape_inference.infer_shapes(sk)
    del g.value_info[:]
    g.value_info.extend(inferred.graph.value_info)
    del g.output[:]
    g.output.extend(inferred.graph.output)
    return model


def _runner(model: onnx.ModelProto, names: list[str], threads: int):
    sess = make_session(with_outputs(model, names), threads=threads)
    want = list(dict.fromkeys(names))

    def run(feed):
        return dict(zip(want, sess.run(want, feed)))
    return run


def _observer(model: onnx.ModelProto, names: list[str], threads: int):
    """``run(feed) -> {name: array}`` over ``observer_session``; the arrays are fresh and
    owned by the caller (the statistics pass overwrites them in place)."""
    sess = observer_session(model, names, threads)
    want = list(dict.fromkeys(names))

    def run(feed):
        return dict(zip(want, sess.run(want, feed)))
    return run


def _threads(cfg: QuantConfig) -> int:
    return cfg.threads or os.cpu_count() or 1


def _select(model, plan, source: CalibSource, cfg: QuantConfig, say):
    """Pass 1 → (selected indices, keys, per-candidate rows for the report)."""
    n = len(source)
    if cfg.size > n:
        raise LscInputError(f"--calib-size {cfg.size} is larger than the calibration pool "
                            f"({n} candidates)")
    keys: dict[int, str] = {}
    rows: dict[int, dict] = {}
    if cfg.method == "random":
        for i, feed in cfg.progress(source.iter_feeds(), total=n, desc="calibration: reading"):
            keys[i] = content_key(feed)
    else:
        layers = plan.score_layers()
        if not layers:
            raise LscInputError(f"--calib-method {cfg.method} needs DPU convolutions to score; "
                                "use --calib-method random")
        run = _observer(model, layers, _threads(cfg))
        terms = {}
        for i, feed in cfg.progress(source.iter_feeds(), total=n,
                                    desc=f"calibration: scoring ({cfg.method})"):
            keys[i] = content_key(feed)
            sc = avis.score(run, layers, feed)
            _check_finite(sc.terms, layers, source.ids[i])
            rows[i] = {"score": sc.score, "excess": sc.excess,
                       "input_variance": avis.input_variance(feed)}
            terms[i] = sc.terms
    idx = sorted(keys)
    if not idx:
        raise LscInputError(f"no readable calibration input in {source.description} "
                            f"({source.unreadable} unreadable)")
    if source.unreadable:
        say(f"calibration: skipped {source.unreadable} unreadable file(s)")
    klist = [keys[i] for i in idx]
    if cfg.method == "random":
        picked = [idx[j] for j in selection.select_random(klist, cfg.size, cfg.seed)]
    else:
        ok = _eligible(rows, idx, cfg, say)
        shortfall = _fill_shortfall(rows, idx, keys, ok, cfg, say)
        scores = [rows[i]["score"] for i in idx]
        if cfg.method == "avis":
            sel = selection.select_avis(scores, ok, klist, cfg.size)
        else:
            sel = selection.select_kcenter([terms[i] for i in idx], scores, ok, klist, cfg.size)
        picked = [idx[j] for j in sel]
        if shortfall is not None:
            shortfall["selected"] = len(picked)
        if len(picked) < cfg.size:
            say(f"calibration: warning: only {len(picked)} of the {len(idx)} candidates are "
                f"usable (asked for {cfg.size}; the others are uniform frames)")
    return picked, keys, rows, shortfall if cfg.method != "random" else None


def _check_finite(terms: np.ndarray, layers: list[str], input_id: str) -> None:
    """LscInputError when the float model's activations overflow on a calibration input (a
    layer's spatial variance that is not finite): no int8 scale can represent them."""
    bad = [t for t, v in zip(layers, terms) if not np.isfinite(v)]
    if not bad:
        return
    where = f"at {bad[0]!r}" + (f" and {len(bad) - 1} more layer(s)" if len(bad) > 1 else "")
    raise LscInputError(f"calibration: the float model's activations overflow on input "
                        f"{input_id} ({where}: spatial variance not finite in float32); the "
                        f"model is numerically broken for these inputs, check its weights and export")


def _fill_shortfall(rows, idx, keys, ok, cfg, say) -> dict | None:
    """When fewer candidates pass the positivity filter than K asked for, the next-best
    frames by the model's own score distribution fill the gap: the non-uniform candidates
    (input variance above the same ``rel_tol`` rule) that failed the filter, ranked by
    their AVIS excess (highest first, ties by content key), until K are eligible. ``ok`` is
    updated in place; the filled rows get ``eligible_by: "excess_rank"``. Returns the
    ``calibration.shortfall`` record, or None when the filter passed K or more."""
    passed = sum(ok)
    if passed >= cfg.size:
        return None
    nonuniform = avis.eligible([rows[i]["input_variance"] for i in idx], cfg.positivity_rel_tol)
    rest = [j for j in range(len(idx)) if not ok[j] and nonuniform[j]]
    rest.sort(key=lambda j: (-rows[idx[j]]["excess"], keys[idx[j]]))
    fill = rest[: cfg.size - passed]
    basis = rows[idx[0]]["eligible_by"]          # what _eligible used: excess | input_variance
    for j in fill:
        ok[j] = True
        rows[idx[j]]["eligible"], rows[idx[j]]["eligible_by"] = True, "excess_rank"
    rec = {"asked": cfg.size, "pool": len(idx), "passed_filter": passed, "filter_basis": basis,
           "filled": len(fill), "filled_by": "excess_rank",
           "uniform": sum(1 for v in nonuniform if not v),
           "filled_excess": [rows[idx[j]]["excess"] for j in fill]}
    say(f"calibration: warning: only {passed} of the {len(idx)} candidates pass the positivity "
        f"filter (asked for {cfg.size}); added the {len(fill)} next-best non-uniform "
        f"candidates by AVIS excess")
    return rec


def _eligible(rows: dict[int, dict], idx: list[int], cfg: QuantConfig, say) -> list[bool]:
    """The positivity filter (lsc.calib.avis): excess score first; when no candidate has a
    positive excess, the inputs' own spatial variance. Each row records its basis."""
    basis = "excess"
    ok = avis.eligible([rows[i]["excess"] for i in idx], cfg.positivity_rel_tol)
    if not any(ok) and any(rows[i]["input_variance"] > 0 for i in idx):
        basis = "input_variance"
        ok = avis.eligible([rows[i]["input_variance"] for i in idx], cfg.positivity_rel_tol)
        say("calibration: no candidate's AVIS excess is positive (the model answers a flat "
            "frame more strongly than these inputs); eligibility falls back to the inputs' "
            "own spatial variance")
    for i, e in zip(idx, ok):
        rows[i]["eligible"], rows[i]["eligible_by"] = e, basis
    if not any(ok):
        raise LscInputError("no informative calibration input: every candidate is uniform "
                            "or near-uniform (AVIS excess score and input variance ~ 0)")
    return ok


def _statistics(model, plan, source, picked, cfg):
    """Pass 2 on ``model`` → (histograms, conv output means, AVIS score per image). The
    scores are computed only for ``method='random'``: AVIS and k-center already scored
    every candidate in pass 1 and the report takes those."""
    convs_out = (list(dict.fromkeys(c.qpoint for c in plan.convs)) if cfg.bias_correction
                 else [])
    layers = plan.score_layers() if cfg.method == "random" else []
    names = list(dict.fromkeys(plan.observed + convs_out))
    chain = ObserverChain(model, names, _threads(cfg))
    hists = {t: AbsHistogram(cfg.bins) for t in plan.observed}
    means = {t: ChannelMean() for t in convs_out}
    layer_set = set(layers)
    scores = {}
    for i, feed in cfg.progress(source.iter_feeds(picked), total=len(picked),
                                desc="calibration: statistics"):
        terms = {}
        for outs, shared in chain.stream(feed):
            for t in list(outs):
                if t in means:
                    means[t].update(outs[t])
                if t in layer_set:
                    terms[t] = spatial_variance_terms([outs[t]])[0]
                x = outs.pop(t)          # the histogram is the last reader: |x| in place
                if t in hists:
                    hists[t].update(x, overwrite=t not in shared)
                del x
            del outs                     # before the next segment allocates its taps
        if layers:
            row = np.array([terms[t] for t in layers])
            _check_finite(row, layers, source.ids[i])
            scores[i] = float(row.mean())
        del feed
    return hists, {t: m.mean() for t, m in means.items()}, scores


def _error(qmodel, ref_outputs, eval_feeds, threads) -> float | None:
    if not eval_feeds:
        return None
    names = list(ref_outputs[0].keys()) if ref_outputs else []
    sess = make_session(qmodel, threads=threads)
    meter = ErrorMeter()
    for feed, ref in zip(eval_feeds, ref_outputs):
        got = dict(zip(names, sess.run(names, feed)))
        for k in names:
            meter.update(ref[k], got[k])
    return meter.value()


def _shipped(qmodel, cfg):
    """(the model that is shipped for ``qmodel``, the finalize's report entries): the
    backend's ``cfg.finalize`` (the DPU-exact rewrite) applied, or ``qmodel`` itself."""
    if cfg.finalize is None:
        return qmodel, {}
    return cfg.finalize(qmodel)


def _reconstruct(model, plan, pos, source, picked, cfg, ref_outputs, eval_feeds):
    """(the float model with the learned weight rounding written in, report section) or
    (``model``, None) without ``cfg.reconstruct`` (lsc.calib.reconstruct)."""
    if not cfg.reconstruct or not plan.convs:
        return model, None
    from lsc.calib import reconstruct

    th = _threads(cfg)

    def build(fm):
        return qdq.build(fm, plan, pos)
    score = ((lambda fm: _error(_shipped(build(fm)[0], cfg)[0], ref_outputs, eval_feeds, th))
             if eval_feeds else None)
    return reconstruct.reconstruct(
        model, plan, pos, build, lambda: (f for _, f in source.iter_feeds(picked)),
        lambda m, names: _runner(m, names, th), score,
        reconstruct.ReconConfig(iters=cfg.reconstruct_iters, seed=cfg.seed, threads=th),
        log.info, progress=cfg.progress)


def _exit_positions(model, plan, pos, source, picked, cfg):
    """(positions, report section) with the DPU exits placed on the CPU region's error, or
    (``pos``, None) without ``cfg.exit_positions`` or exits (lsc.calib.exit_positions)."""
    if not cfg.exit_positions:
        return pos, None
    from lsc.calib import exit_positions

    return exit_positions.place(
        model, plan, pos, cfg.fixpos, cfg.act_rules, (f for _, f in source.iter_feeds(picked)),
        exit_positions.ExitConfig(samples=cfg.exit_samples, threads=_threads(cfg)), log.info)


def _refine_positions(model, plan, pos, source, picked, cfg, ref_outputs, eval_feeds,
                      settled=frozenset()):
    """(refined positions, report section) or (``pos``, None) without
    ``cfg.refine_positions`` (lsc.calib.position_refine); guarded by the held-out output
    error of the shipped form when there are evaluation images. ``settled``: group roots
    the exit placement chose, left alone."""
    if not cfg.refine_positions:
        return pos, None
    from lsc.calib import position_refine

    th = _threads(cfg)
    score = ((lambda p: _error(_shipped(qdq.build(model, plan, p)[0], cfg)[0], ref_outputs,
                               eval_feeds, th)) if eval_feeds else None)
    return position_refine.refine(
        model, plan, pos, cfg.fixpos, cfg.act_rules, (f for _, f in source.iter_feeds(picked)),
        position_refine.RefineConfig(samples=cfg.refine_samples, threads=th), score, log.info,
        settled)


def _variant(model, plan, source, picked, cfg, ref_outputs, eval_feeds, stats=None):
    """Passes 2-4 for one float model (plain or equalized). Every output error (before and
    after bias correction, the bias-correction guard's per-sweep scores and hence the
    equalization decision) is measured on the shipped form of the candidate, i.e. after
    ``cfg.finalize`` when one is given. ``stats``: pass 2's result of an earlier call on the
    same model (its ``"stats"``), reused instead of recomputed."""
    hists, fp_means, scores = stats or _statistics(model, plan, source, picked, cfg)
    pos = qdq.resolve_positions(plan, model, hists, cfg.fixpos, cfg.act_rules)
    pos, exits = _exit_positions(model, plan, pos, source, picked, cfg)
    settled = frozenset(exits["placed"]) if exits else frozenset()
    pos, refined = _refine_positions(model, plan, pos, source, picked, cfg, ref_outputs,
                                     eval_feeds, settled)
    th = _threads(cfg)
    fmodel, recon = _reconstruct(model, plan, pos, source, picked, cfg, ref_outputs, eval_feeds)
    q0, info0 = qdq.build(fmodel, plan, pos)
    f0 = _shipped(q0, cfg)
    err0 = _error(f0[0], ref_outputs, eval_feeds, th)
    section = {"enabled": cfg.bias_correction}
    qmodel, info, err, final = q0, info0, err0, f0
    if cfg.bias_correction and plan.convs:
        def feeds():
            return cfg.progress((f for _, f in source.iter_feeds(picked)), total=len(picked),
                                desc="bias correction")
        scorer = ((lambda qm: _error(_shipped(qm, cfg)[0], ref_outputs, eval_feeds, th))
                  if eval_feeds else None)
        deltas, bc = bias_correction.correct(
            lambda d: qdq.build(fmodel, plan, pos, d), fmodel, plan.convs, fp_means, feeds,
            lambda m, names: _runner(m, names, th), cfg.bias_correction_sweeps, scorer)
        if deltas is not None:
            qmodel, info = qdq.build(fmodel, plan, pos, deltas)
            final = _shipped(qmodel, cfg)
            err = _error(final[0], ref_outputs, eval_feeds, th)
        section.update(bc)
    return {"model": qmodel, "info": info, "positions": pos, "scores": scores,
            "bias_correction": section, "error": err, "error_before_bc": err0,
            "final": final, "float_model": model, "reconstruction": recon,
            "position_refinement": refined, "exit_positions": exits,
            "hists": {t: h.amax for t, h in hists.items()},
            "stats": (hists, fp_means, scores)}


def quantize(model: onnx.ModelProto, dpu_nodes: set[str], source: CalibSource,
             cfg: QuantConfig | None = None, log_fn: Callable[[str], None] | None = None
             ) -> QuantResult:
    """Calibrate on ``source`` and return the QDQ model plus the report sections
    ``calibration`` and ``quantization`` (docs/calibration.md describes every field)."""
    cfg = cfg or QuantConfig()
    cfg.validate()
    say = log_fn or log.info
    t0 = time.perf_counter()
    model = _infer_shapes(_with_node_keys(model))
    plan = qdq.plan(model, set(dpu_nodes))
    if not plan.observed:
        say("quantization: no DPU node, the model stays float")
        note = {"skipped": "no DPU node to quantize"}
        return QuantResult(model, {"calibration": {"method": cfg.method, **note},
                                   "quantization": {"fix_pos": {}, **note}})
    if source.kind == "synthetic":
        say(f"calibration: no --calib given, using the built-in synthetic lunar scenes "
            f"({len(source)} candidates)")
    picked, keys, rows, shortfall = _select(model, plan, source, cfg, say)
    t_select = time.perf_counter() - t0
    picked_set = set(picked)
    rest = sorted((i for i in keys if i not in picked_set), key=lambda i: keys[i])
    eval_idx = sorted(rest[: cfg.eval_samples] or sorted(picked, key=lambda i: keys[i])
                      [: cfg.eval_samples])
    eval_feeds = [f for _, f in source.iter_feeds(eval_idx)]
    ref_outputs = []
    if eval_feeds:
        ref_sess = make_session(model, threads=_threads(cfg))
        out_names = [o.name for o in model.graph.output]
        ref_outputs = [dict(zip(out_names, ref_sess.run(out_names, f))) for f in eval_feeds]
        del ref_sess

    eq_stats = {"mode": cfg.equalization, "applied": False, "pairs": []}
    pairs = equalization.find_pairs(model, plan.dpu_nodes) if cfg.equalization != "off" else []
    if cfg.equalization == "auto" and not eval_feeds:
        eq_stats["skipped"] = "no evaluation images (eval_samples = 0)"
        pairs = []
    plain = None
    # --reconstruct with equalization auto: decide on the candidates without reconstruction
    # (reconstructing both would double its cost), then reconstruct the chosen one.
    dcfg = (dataclasses.replace(cfg, reconstruct=False)
            if cfg.reconstruct and pairs and cfg.equalization == "auto" else cfg)
    if cfg.equalization != "on" or not pairs:
        plain = _variant(model, plan, source, picked, dcfg, ref_outputs, eval_feeds)
    chosen = plain
    if pairs:
        eq_model, st = equalization.equalize(model, plan.dpu_nodes)
        eq = _variant(eq_model, plan, source, picked, dcfg, ref_outputs, eval_feeds)
        eq_stats.update(st)
        eq_stats["output_error_with"] = eq["error"]
        if plain is not None:
            eq_stats["output_error_without"] = plain["error"]
        if plain is None or eq["error"] < 0.99 * plain["error"]:
            chosen = eq
            eq_stats["applied"] = True
    result = chosen
    if dcfg is not cfg:
        result = _variant(eq_model if eq_stats["applied"] else model, plan, source, picked, cfg,
                          ref_outputs, eval_feeds, stats=chosen["stats"])   # same statistics

    layers = plan.score_layers()
    cand = []
    for i in sorted(keys, key=lambda i: keys[i]):
        row = {"id": source.ids[i], "key": keys[i][:16], "selected": i in picked_set}
        row.update(rows.get(i, {}))
        cand.append(row)
    selected = []
    for i in sorted(picked, key=lambda i: keys[i]):
        s = rows[i]["score"] if i in rows else result["scores"].get(i)
        selected.append({"id": source.ids[i], "key": keys[i][:16], "score": s})
    calibration = {
        "method": cfg.method, "source": source.info(), "pool": len(keys),
        "size": cfg.size, "selected_count": len(picked), "seed": cfg.seed,
        "score_layers": layers, "positivity_rel_tol": cfg.positivity_rel_tol,
        "excluded": sum(1 for r in rows.values() if not r.get("eligible", True)),
        "selected": selected, "candidates": cand,
        "held_out_ids": [source.ids[i] for i in eval_idx],
        **({"shortfall": shortfall} if shortfall is not None else {}),
        "seconds": round(time.perf_counter() - t0, 3), "selection_seconds": round(t_select, 3),
    }
    info = result["info"]
    quantization = {
        "fix_pos_method": cfg.fixpos, "fix_pos": info["fix_pos"],
        "adjustments": result["positions"].adjustments,
        "bias_saturated": info["bias_saturated"],
        "bias_correction": result["bias_correction"],
        **({"reconstruction": result["reconstruction"]} if result["reconstruction"] else {}),
        **({"position_refinement": result["position_refinement"]}
           if result["position_refinement"] else {}),
        **({"exit_positions": result["exit_positions"]} if result["exit_positions"] else {}),
        "equalization": eq_stats,
        "output_error": _output_error(result, cfg, [source.ids[i] for i in eval_idx], say),
        "dpu_nodes": len(plan.dpu_nodes), "quantized_tensors": len(plan.observed),
        "convs": len(plan.convs),
    }
    if cfg.sensitivity:
        from lsc.calib import sensitivity

        n = max(1, cfg.sensitivity_samples)
        quantization["sensitivity"] = sensitivity.analyze(
            result["model"], result["float_model"], plan, info["qname"], eval_feeds[:n],
            threads=_threads(cfg), ids=[source.ids[i] for i in eval_idx[:n]],
            progress=cfg.progress)
        say(f"quantization: sensitivity of {len(quantization['sensitivity']['layers'])} layers "
            f"on {min(n, len(eval_feeds))} held-out input(s) in "
            f"{quantization['sensitivity']['seconds']:.1f} s")
    quantization["seconds"] = round(time.perf_counter() - t0, 3)
    qmodel, extra = result["final"]
    quantization.update(extra)
    qmodel, quantization["opset"] = _write_opset(qmodel, say)
    return QuantResult(qmodel, {"calibration": calibration, "quantization": quantization})


def _output_error(result: dict, cfg: QuantConfig, eval_ids: list[str], say) -> dict:
    """report.json's ``quantization.output_error``; a ``warning`` (also said) when the INT8
    outputs are further than ``INT8_ERROR_WARNING`` from FP32."""
    err = result["error"]
    out = {"metric": "mean relative L2 over model outputs, INT8 vs FP32", "int8_vs_fp32": err,
           "before_bias_correction": result["error_before_bc"],
           "measured_on": "finalized" if cfg.finalize is not None else "qdq", "eval_ids": eval_ids}
    if err is not None and not err <= INT8_ERROR_WARNING:
        out["warning"] = (f"INT8 vs FP32 mean output rel-L2 {err:.3g} > {INT8_ERROR_WARNING} on "
                          f"{len(eval_ids)} held-out calibration images: the INT8 model does not "
                          f"keep the FP32 model's outputs ("
                          + ("the weight rounding was reconstructed" if cfg.reconstruct
                             else "try --reconstruct")
                          + "; `lsc compile --sensitivity` ranks the layers)")
        say(f"quantization: warning: {out['warning']}")
    return out


def _write_opset(qmodel: onnx.ModelProto, say) -> tuple[onnx.ModelProto, dict]:
    """``qmodel`` at default-domain opset ``min(its opset, QDQ_MAX_OPSET)`` → (model, report
    entry {"model": opset in, "written": opset out}). Only the opset changes: nodes,
    initializers, value_info and metadata stay as they are (the converter's compatible
    adapters change no node; a conversion that would change one is refused and the model
    kept at its opset, with a warning)."""
    from lsc.ir.graph import default_opset

    src = default_opset(qmodel)
    entry = {"model": src, "written": src}
    if src is None or src <= QDQ_MAX_OPSET:
        return qmodel, entry
    try:
        conv = onnx.version_converter.convert_version(qmodel, QDQ_MAX_OPSET)
    except Exception as exc:  # the converter raises bare RuntimeErrors / assertion failures
        why = " ".join(str(exc).split())[:200] or type(exc).__name__
        say(f"quantization: warning: cannot write the QDQ model at opset {QDQ_MAX_OPSET} "
            f"({why}); it stays at {src}, which ONNX Runtime loads only with graph "
            f"optimizations off")
        entry["warning"] = f"kept at opset {src}: {why}"
        return qmodel, entry

    def sig(g):
        return [(n.op_type, n.domain, list(n.input), list(n.output), n.name,
                 [a.SerializeToString() for a in n.attribute]) for n in g.node]

    if sig(conv.graph) != sig(qmodel.graph):
        say(f"quantization: warning: converting the QDQ model to opset {QDQ_MAX_OPSET} would "
            f"rewrite nodes; it stays at {src}, which ONNX Runtime loads only with graph "
            f"optimizations off")
        entry["warning"] = f"kept at opset {src}: conversion to {QDQ_MAX_OPSET} rewrites nodes"
        return qmodel, entry
    out = onnx.ModelProto()
    out.CopyFrom(qmodel)
    del out.opset_import[:]
    out.opset_import.extend(conv.opset_import)
    entry["written"] = QDQ_MAX_OPSET
    return out, entry
