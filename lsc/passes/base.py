"""Pass base class, rewrite-rule helper and the pass manager.

A pass takes a valid ONNX model and returns a valid ONNX model (checked after every pass,
FINN-style, so any intermediate can be dumped and resumed). Semantics-preserving passes
(``preserves_semantics = True``) are tested for ORT equivalence; legalizing passes change
semantics and measure their deviation: the manager computes, after each of them, the
cosine similarity and relative L2 of every model output against the unmodified model on
the context's fidelity inputs.

Fixed-point passes declare ``max_iterations``; the manager re-runs them while they report
changes, never more than that cap, and records whether they converged.

Node names are unique and non-empty throughout (``name_nodes``; the importer names every node
once): the manager names the nodes of an unnamed input model before the first pass, and after
each pass names the nodes it added without a name (``<op_type>_<index>``-style) and raises
``LscInternalError`` naming the pass if it left two nodes with one name.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol

import numpy as np
import onnx

from lsc.errors import LscInputError, LscInternalError
from lsc.passes.forwards import OutputCache


class FeedSource(Protocol):
    """Anything that yields model feeds: the calibration sources implement this."""

    def feeds(self, limit: int | None = None) -> Iterable[dict[str, np.ndarray]]: ...


@dataclass
class PassContext:
    """What passes may read besides the model.

    ``fidelity_source`` supplies inputs on which legalizing passes fit their compensation and
    the manager measures fidelity; ``fidelity_samples`` bounds how many are drawn. ``oracle``
    is the compile backend's support oracle (``lsc.backends.base.SupportOracle``; the DPU's
    target rule table): legalizing passes rewrite only what it says the target cannot run
    (``None``: a pass falls back to the default DPU target's rules or does nothing, as its
    docstring says). ``forwards`` holds whole-model outputs on the fidelity feeds, shared by
    the passes' comparisons and the manager's checks (``lsc.passes.forwards``).
    """

    fidelity_source: FeedSource | None = None
    oracle: Any = None
    fidelity_samples: int = 8
    options: dict[str, Any] = field(default_factory=dict)
    debug: bool = False
    log: Callable[[str], None] = lambda msg: None
    forwards: OutputCache = field(default_factory=OutputCache)

    def sample_feeds(self) -> list[dict[str, np.ndarray]]:
        if self.fidelity_source is None:
            return []
        return list(self.fidelity_source.feeds(self.fidelity_samples))

    def sample_key(self, start: int, stop: int) -> tuple[str, int, int]:
        """The ``forwards`` key of feeds ``start .. stop-1`` of the fidelity source."""
        return ("context", start, stop)


@dataclass
class PassResult:
    model: onnx.ModelProto
    changes: int = 0
    stats: dict[str, Any] = field(default_factory=dict)


class Pass:
    """One transformation. Subclasses set ``name`` and implement ``run``.

    ``requires``/``ensures`` return None when satisfied or a reason string otherwise.
    """

    name: str = ""
    description: str = ""
    preserves_semantics: bool = True
    legalizing: bool = False
    max_iterations: int = 1
    # ``lsc compile --pass-option KEY=VALUE`` keys this pass reads from ``ctx.options``
    # (values arrive as strings) → one-line description; the driver refuses unknown keys.
    options: dict[str, str] = {}

    def requires(self, model: onnx.ModelProto) -> str | None:
        return None

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        raise NotImplementedError  # abstract

    def ensures(self, model: onnx.ModelProto) -> str | None:
        return None


class RewriteRule:
    """Pattern → check (returns a reason when it does not apply) → replacement.

    ``match`` returns either a match object (anything truthy that ``rewrite`` understands) or
    a ``str`` reason for a near miss, or None when the node is not even a candidate.
    ``rewrite`` edits the graph in place and returns the number of changes it made.
    """

    name: str = ""

    def match(self, node: onnx.NodeProto, view: "GraphView"):
        raise NotImplementedError  # abstract

    def rewrite(self, match, view: "GraphView") -> int:
        raise NotImplementedError  # abstract


class GraphView:
    """Lookups over a graph that rules share during one sweep; rebuilt after every rewrite."""

    def __init__(self, model: onnx.ModelProto):
        from lsc.ir import graph as g

        self.model = model
        self.graph = model.graph
        self.refresh()
        self.names = g.NameGen(model.graph)

    def refresh(self) -> None:
        from lsc.ir import graph as g

        # Holding the node wrappers keeps protobuf's Python objects (and so their ids) alive.
        self.nodes = list(self.graph.node)
        self.alive = {id(n) for n in self.nodes}
        self.producer = g.producers(self.graph)
        self.consumers = g.consumers(self.graph)
        self.inits = g.initializer_map(self.graph)
        self.outputs = g.graph_output_names(self.graph)

    def const(self, name: str) -> np.ndarray | None:
        from lsc.ir import graph as g

        return g.get_constant(self.graph, name, self.inits)


class RuleSetPass(Pass):
    """A pass made of rewrite rules applied in one sweep per iteration, counting per rule.

    ``view_class`` picks the lookups rules see; ``finish`` runs once after a sweep that
    changed something (clean-up shared by all rules).
    """

    rules: list[RewriteRule] = []
    view_class: type["GraphView"] | None = None  # None: GraphView

    def finish(self, model: onnx.ModelProto) -> None:
        return None

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        view = (self.view_class or GraphView)(model)
        counts = {r.name: 0 for r in self.rules}
        misses: dict[str, list[str]] = {r.name: [] for r in self.rules}
        changes = 0
        for rule in self.rules:
            for node in list(view.nodes):
                if id(node) not in view.alive:
                    continue
                m = rule.match(node, view)
                if m is None:
                    continue
                if isinstance(m, str):
                    if len(misses[rule.name]) < 20:
                        misses[rule.name].append(f"{node.name or node.op_type}: {m}")
                    continue
                n = rule.rewrite(m, view)
                if n:
                    counts[rule.name] += 1
                    changes += n
                    view.refresh()
        if changes:
            self.finish(model)
        stats: dict[str, Any] = {"rules": counts}
        if ctx.debug:
            stats["near_misses"] = {k: v for k, v in misses.items() if v}
        return PassResult(model, changes, stats)


def name_nodes(graph: onnx.GraphProto, duplicates: str = "rename") -> int:
    """Give every node of ``graph`` a unique, non-empty name, in place; → nodes renamed.

    Deterministic: a non-empty name no other node carries is kept; an empty name becomes
    ``<op_type>_<index>`` (index: the node's position in ``graph.node``); of nodes sharing
    one name the first keeps it and the others become ``<name>_<index>``. A candidate
    that is taken (by a kept name or an earlier rename) gets ``_1``, ``_2``, ... appended.
    ``duplicates="raise"`` raises ``ValueError`` naming the first shared name instead of
    renaming (empty names are still filled in).
    """
    counts: dict[str, int] = {}
    for n in graph.node:
        counts[n.name] = counts.get(n.name, 0) + 1
    dup = next((name for name, c in counts.items() if name and c > 1), None)
    if dup is not None and duplicates == "raise":
        raise ValueError(f"{counts[dup]} nodes are named {dup!r}")
    if "" not in counts and dup is None:
        return 0
    taken = {name for name, c in counts.items() if name and c == 1}
    seen: set[str] = set()
    renamed = 0
    for i, n in enumerate(graph.node):
        if n.name and counts[n.name] == 1:
            continue
        if n.name and n.name not in seen:       # first of a shared name keeps it
            seen.add(n.name)
            taken.add(n.name)
            continue
        base = f"{n.name}_{i}" if n.name else f"{n.op_type or 'node'}_{i}"
        name, k = base, 0
        while name in taken or name in counts:
            k += 1
            name = f"{base}_{k}"
        taken.add(name)
        n.name = name
        renamed += 1
    return renamed


def infer_shapes(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of ``model`` with its value_info (and output types) from shape inference,
    stale value_info dropped first (passes change shapes).

    Inference runs on a skeleton without the large float initializers (declared as typed
    graph inputs instead: no op reads a weight's values to infer a shape, and data
    propagation follows integer shape tensors, which stay), so the weights are copied once
    instead of being serialized, parsed and copied back (as ``lsc.calib.quantize`` does for
    its own inference)."""
    from lsc.ir.graph import weightless_skeleton

    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    del g.value_info[:]
    sk = weightless_skeleton(m, value_info=False)
    try:
        inferred = onnx.shape_inference.infer_shapes(sk, strict_mode=False, data_prop=True)
    except Exception:  # inference is best effort; the checker decides validity
        return m
    g.value_info.extend(inferred.graph.value_info)
    del g.output[:]
    g.output.extend(inferred.graph.output)
    return m


def output_fidelity(reference: dict[str, np.ndarray],
                    candidate: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per output: cosine similarity and relative L2 (||c - r|| / ||r||), float64."""
    result = {}
    for name, ref in reference.items():
        r = np.asarray(ref, dtype=np.float64).ravel()
        c = np.asarray(candidate[name], dtype=np.float64).ravel()
        nr, nc = np.linalg.norm(r), np.linalg.norm(c)
        cos = float(r @ c / (nr * nc)) if nr > 0 and nc > 0 else float(nr == nc)
        rel = float(np.linalg.norm(c - r) / nr) if nr > 0 else float(np.linalg.norm(c))
        result[name] = {"cosine": cos, "rel_l2": rel}
    return result


def fidelity_over(reference_model: onnx.ModelProto, model: onnx.ModelProto,
                  feeds: list[dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Fidelity of ``model`` vs ``reference_model`` pooled over ``feeds`` (all outputs)."""
    from lsc.ir.ort import make_session

    ref_sess, sess = make_session(reference_model), make_session(model)
    names = [o.name for o in ref_sess.get_outputs()]
    refs: dict[str, list] = {n: [] for n in names}
    cands: dict[str, list] = {n: [] for n in names}
    for f in feeds:
        for n, v in zip(names, ref_sess.run(names, f)):
            refs[n].append(v.ravel())
        for n, v in zip(names, sess.run(names, f)):
            cands[n].append(v.ravel())
    return output_fidelity({n: np.concatenate(v) for n, v in refs.items()},
                           {n: np.concatenate(v) for n, v in cands.items()})


@dataclass
class PassRecord:
    name: str
    changes: int
    seconds: float
    iterations: int
    converged: bool
    preserves_semantics: bool
    stats: dict[str, Any]
    fidelity: dict[str, dict[str, float]] | None = None
    fidelity_seconds: float = 0.0
    fidelity_forwards: int = 0

    def to_json(self) -> dict[str, Any]:
        d = {"name": self.name, "changes": self.changes, "seconds": round(self.seconds, 4),
             "iterations": self.iterations, "converged": self.converged,
             "preserves_semantics": self.preserves_semantics, "stats": self.stats}
        if self.fidelity is not None:
            d["fidelity"] = self.fidelity
            d["fidelity_seconds"] = round(self.fidelity_seconds, 4)
            d["fidelity_forwards"] = self.fidelity_forwards
        return d


class PassManager:
    """Runs passes in order, checks the model after each, records stats, dumps on request."""

    def __init__(self, passes: list[Pass], dump_after: Path | None = None,
                 check: bool = True):
        self.passes = passes
        self.dump_after = dump_after
        self.check = check
        self.records: list[PassRecord] = []

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> onnx.ModelProto:
        # Passes edit the model they are given: the unmodified model's outputs on the fidelity
        # feeds are taken (and kept in ctx.forwards) before the first pass runs.
        feeds: list[dict[str, np.ndarray]] = []
        reference = None
        if ctx.fidelity_source is not None and any(not p.preserves_semantics for p in self.passes):
            feeds = ctx.sample_feeds()
            reference = ctx.forwards.pin(model, feeds, ctx.sample_key(0, len(feeds)))
        names = [n.name for n in model.graph.node]
        if "" in names or len(set(names)) != len(names):   # name a copy: the caller's model stays
            named = onnx.ModelProto()
            named.CopyFrom(model)
            name_nodes(named.graph)
            model = named
        for index, p in enumerate(self.passes):
            reason = p.requires(model)
            if reason:
                raise LscInternalError(f"pass {p.name}: precondition failed: {reason}")
            start = time.perf_counter()
            total, iterations, stats, converged = 0, 0, {}, True
            while True:
                iterations += 1
                result = p.run(model, ctx)
                model = result.model
                total += result.changes
                _merge_stats(stats, result.stats)
                if result.changes == 0 or iterations >= p.max_iterations:
                    converged = result.changes == 0 or p.max_iterations == 1
                    break
            try:
                name_nodes(model.graph, duplicates="raise")
            except ValueError as exc:
                raise LscInternalError(f"pass {p.name} left duplicate node names: {exc}")
            if total:
                model = infer_shapes(model)
            seconds = time.perf_counter() - start
            reason = p.ensures(model)
            if reason:
                raise LscInternalError(f"pass {p.name}: postcondition failed: {reason}")
            if self.check:
                try:
                    onnx.checker.check_model(model)
                except onnx.checker.ValidationError as exc:
                    raise LscInternalError(
                        f"pass {p.name} produced an invalid model: {str(exc).splitlines()[0]}")
            record = PassRecord(p.name, total, seconds, iterations, converged,
                                p.preserves_semantics, stats)
            if not p.preserves_semantics and reference is not None:
                t0, runs = time.perf_counter(), ctx.forwards.forwards
                record.fidelity = ctx.forwards.fidelity(model, feeds,
                                                        ctx.sample_key(0, len(feeds)))
                record.fidelity_seconds = time.perf_counter() - t0
                record.fidelity_forwards = ctx.forwards.forwards - runs
            self.records.append(record)
            ctx.log(_summary_line(record))
            if self.dump_after is not None:
                self.dump_after.mkdir(parents=True, exist_ok=True)
                onnx.save(model, str(self.dump_after / f"{index:02d}_{p.name}.onnx"))
        ctx.forwards.clear()   # the held outputs are of no use after the pipeline
        return model


def _merge_stats(acc: dict, new: dict) -> None:
    for k, v in new.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and isinstance(acc.get(k), (int, float)):
            acc[k] = acc[k] + v
        elif isinstance(v, dict) and isinstance(acc.get(k), dict):
            _merge_stats(acc[k], v)
        else:
            acc[k] = v


def _summary_line(r: PassRecord) -> str:
    line = f"  pass {r.name:<28} changes {r.changes:>5}  {r.seconds * 1000:8.1f} ms"
    if r.fidelity:
        worst = min(r.fidelity.items(), key=lambda kv: kv[1]["cosine"])
        line += (f"  fidelity: min cosine {worst[1]['cosine']:.6f} ({worst[0]}), "
                 f"max rel-L2 {max(v['rel_l2'] for v in r.fidelity.values()):.4g}")
    if r.stats.get("fidelity_line"):      # a pass's own figure (e.g. per head branch)
        line += f"\n    {r.stats['fidelity_line']}"
    return line


# ---------------------------------------------------------------------------------------
# Registry: passes register themselves by name; the driver builds pipelines from names.

_REGISTRY: dict[str, type[Pass]] = {}


def register(cls: type[Pass]) -> type[Pass]:
    if not cls.name:
        raise LscInternalError(f"pass class {cls.__name__} has no name")
    _REGISTRY[cls.name] = cls
    return cls


def registered() -> dict[str, type[Pass]]:
    import lsc.passes.pipeline  # noqa: F401  (imports every pass module, which registers)

    return dict(_REGISTRY)


def build_pipeline(names: list[str]) -> list[Pass]:
    reg = registered()
    unknown = [n for n in names if n not in reg]
    if unknown:
        raise LscInputError(f"unknown pass {unknown[0]!r} (known: {', '.join(sorted(reg))})")
    return [reg[n]() for n in names]
