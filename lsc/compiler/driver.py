"""The compile driver: runs the stages in order and writes OUT_DIR atomically.

import → passes → partition (the chosen backend's support oracle; fallback report) →
calibration + quantization (the backend's scheme) → the backend and its reference chain
(``dpu`` → ``ort`` → ``fp32``: model.xmodel, quantized.onnx, optimized.onnx), each found
through the registry and never named here → report.json. Every flag and
input is validated before anything is written; the output directory appears only when every
stage succeeded (lsc.compiler.outdir).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable


from lsc.backends.base import CompileRequest, Stage
from lsc.calib.quantize import quantize
from lsc.compiler import report as report_io
from lsc.compiler.fallback_report import format_report
from lsc.compiler.config import CompileOptions
from lsc.compiler.importer import import_model, model_summary
from lsc.compiler.outdir import atomic_dir, check_destination
from lsc.errors import LscInputError, LscInternalError
from lsc.ir.partition import Device
from lsc.ir.progress import OFF, Progress
from lsc.passes.base import PassContext, PassManager, build_pipeline
from lsc.passes.partition import partition
from lsc.passes.pipeline import select_passes

# Defaults of the calibration stage: k-center coverage selection of K = 16 from a pool of
# max(64, 2K) candidates (a selection needs a pool to choose from; the synthetic source
# renders any number). Chosen by measurement: docs/calibration.md, "The default".
DEFAULT_CALIB_METHOD = "kcenter"
DEFAULT_CALIB_POOL = 64
DEFAULT_CALIB_SIZE = 16


@dataclass
class CompileResult:
    out_dir: Path
    report: dict[str, Any]


class _Stages:
    """Wall time per stage, for report.json's ``stage_seconds``."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def timed(self, name: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.seconds[name] = round(time.perf_counter() - t0, 4)


def compile_model(opts: CompileOptions, log: Callable[[str], None] = print,
                  progress: Progress = OFF) -> CompileResult:
    """Compile ``opts.model`` into ``opts.resolved_out_dir()``; ``log`` receives the stage
    lines, ``progress`` draws the bars of the calibration loops (lsc.ir.progress)."""
    from lsc.calib.quantize import QuantConfig
    from lsc.calib.sources import open_source

    opts.validate()
    out_dir = opts.resolved_out_dir()
    check_destination(out_dir)
    pass_names = select_passes(list(opts.passes) if opts.passes else None,
                               list(opts.skip_passes), opts.legalize)
    backend, target, chain = _backends(opts)
    backend_options = backend.check_options(dict(opts.backend_options))
    pass_options = _pass_options(opts, pass_names)
    oracle, scheme = backend.oracle(target), backend.quant_scheme(target)
    size = opts.calib_size or min(DEFAULT_CALIB_SIZE, opts.calib_pool or DEFAULT_CALIB_SIZE)
    synthetic_pool = opts.calib_pool or max(DEFAULT_CALIB_POOL, 2 * size)
    qcfg = QuantConfig(method=opts.calib_method or DEFAULT_CALIB_METHOD, size=size,
                       seed=opts.seed, bias_correction=opts.bias_correction,
                       equalization=opts.equalization, sensitivity=opts.sensitivity,
                       reconstruct=opts.reconstruct, reconstruct_iters=opts.reconstruct_iters,
                       refine_positions=opts.refine_positions,
                       exit_positions=opts.exit_positions, progress=progress)
    qcfg.validate()
    stages = _Stages()

    imported = stages.timed("import", import_model, opts.model, opts.input_shapes)
    log(f"lsc: imported {opts.model} (opset {imported.source_opset}"
        + (f" → {imported.opset}" if imported.opset != imported.source_opset else "")
        + f", {len(imported.model.graph.node)} nodes)")
    model_json = {"path": str(opts.model), "sha256": imported.sha256,
                  "source_opset": imported.source_opset, "opset": imported.opset,
                  **model_summary(imported.model)}

    # A folder or array file offers all its inputs unless --calib-pool limits them.
    source = open_source(opts.calib, imported.model, pool=opts.calib_pool,
                         default_count=synthetic_pool,
                         seed=opts.seed, convention=opts.preprocess)
    if len(source) < size:
        raise LscInputError(f"--calib-size {size} is larger than the calibration pool "
                            f"({len(source)} usable inputs)")
    log(f"lsc: calibration source: {source.info()['description']}"
        + (" (no --calib given: the built-in default)" if opts.calib is None else ""))

    ctx = PassContext(fidelity_source=source, fidelity_samples=opts.fidelity_samples, oracle=oracle,
                      options={"silu_compensation": opts.silu_compensation,
                               "silu_reconstruct": opts.silu_reconstruct,
                               **pass_options},
                      debug=opts.debug, log=log)
    manager = PassManager(build_pipeline(pass_names), dump_after=opts.dump_after)
    log("lsc: passes")
    optimized = stages.timed("passes", manager.run, imported.model, ctx)

    part = stages.timed("partition", partition, optimized, oracle)
    log(format_report(part.to_json(), passes=[r.to_json() for r in manager.records]))

    qmodel, quant_sections = optimized, {}
    if scheme is not None:
        log(f"lsc: calibrating ({qcfg.method}, K={size} of {len(source)}) and quantizing "
            f"({scheme.name})")
        finalize = (None if scheme.finalize is None else
                    lambda m, fin=scheme.finalize: fin(m, partition=part))
        qcfg = dataclasses.replace(qcfg, finalize=finalize, act_rules=scheme.act_rules)
        qres = stages.timed("quantize", quantize, optimized, part.nodes_on(Device.DPU), source,
                            qcfg, log)
        qmodel, quant_sections = qres.model, qres.report_sections

    report: dict[str, Any] = {
        "schema_version": report_io.SCHEMA_VERSION,
        "lsc_version": _version(),
        "backend": backend.name,
        "target": target,
        "model": model_json,
        "options": _options_json(opts, pass_names, qcfg, backend.name, target),
        "passes": [r.to_json() for r in manager.records],
        "optimized": model_summary(optimized),
        "partition": part.to_json(),
        **quant_sections,
        "backends": {},
        "artifacts": {},
    }
    with atomic_dir(out_dir) as tmp:
        for b in chain:
            request = CompileRequest(qmodel if b.stage == Stage.QUANTIZED else optimized, optimized,
                                     part, target if b is backend else None,
                                     backend_options if b is backend else {})
            art = stages.timed(f"backend:{b.name}", b.compile, request, tmp)
            report["backends"][b.name] = dict(art.report)
            report["artifacts"][b.name] = {"files": list(art.files), "summary": art.summary}
            if art.summary:
                log(f"lsc: {b.name}: {art.summary}")
        attribute_pass_costs(report)
        report["stage_seconds"] = stages.seconds
        (tmp / report_io.REPORT_NAME).write_text(report_io.dumps(report))
    files = [f for b in chain for f in report["artifacts"][b.name]["files"]] + [report_io.REPORT_NAME]
    log(f"lsc: wrote {out_dir}/ ({', '.join(files)})")
    return CompileResult(out_dir, report)


def attribute_pass_costs(report: dict[str, Any]) -> None:
    """Per pass that lists ``stats.created_nodes``: what those nodes cost in each compiled
    backend that reports per-layer cycles (``backends.<b>.estimated_latency.per_layer``; a
    layer is named after the ONNX node it starts from, and activations fused into a created
    node are inside its layer), summed into ``stats.cost.<b>`` = {layers, instructions, cycles,
    share_of_total_cycles, per_rewrite: {original node: cycles}}. Created names follow
    ``<pass>/<original node>/<role>`` (or ``<pass>/<original node>``)."""
    for rec in report.get("passes", []):
        created = set((rec.get("stats") or {}).get("created_nodes") or ())
        if not created:
            continue
        cost: dict[str, Any] = {}
        for bname, b in report.get("backends", {}).items():
            lat = b.get("estimated_latency") if isinstance(b, dict) else None
            if not lat or "per_layer" not in lat:
                continue
            # the quantizer may spell a created node out (HardSigmoid → <name>_dpu_hardsigmoid_x)
            owner = {}
            for e in lat["per_layer"]:
                name = str(e.get("name", ""))
                hit = name if name in created else max(
                    (c for c in created if name.startswith(c + "_")), key=len, default=None)
                if hit is not None:
                    owner[id(e)] = hit
            layers = [e for e in lat["per_layer"] if id(e) in owner]
            cycles = sum(int(e.get("cycles", 0)) for e in layers)
            per: dict[str, int] = {}
            for e in layers:
                parts = owner[id(e)].split("/")
                orig = "/".join(parts[1:-1]) if len(parts) > 2 else "/".join(parts[1:])
                per[orig] = per.get(orig, 0) + int(e.get("cycles", 0))
            total = int(lat.get("total_cycles", 0))
            cost[bname] = {"layers": len(layers),
                           "instructions": sum(int(e.get("instructions", 0)) for e in layers),
                           "cycles": cycles,
                           "share_of_total_cycles": round(cycles / total, 6) if total else 0.0,
                           "per_rewrite": per}
        if cost:
            rec["stats"]["cost"] = cost


def _pass_options(opts: CompileOptions, pass_names: list[str]) -> dict[str, str]:
    """``--pass-option`` pairs, each a key that one of the selected passes declares."""
    from lsc.passes.base import registered

    known = {k: n for n in pass_names for k in registered()[n].options}
    for key, _ in opts.pass_options:
        if key not in known:
            raise LscInputError(f"--pass-option {key}: no selected pass reads it (known: "
                                f"{', '.join(sorted(known)) or 'none'})")
    return dict(opts.pass_options)


def _backends(opts: CompileOptions):
    """(backend, target name, reference chain) for ``--backend`` / ``--target``."""
    from lsc.backends import registry

    backend = registry.get(opts.backend)
    if not backend.selectable:
        choices = [b.name for b in registry.all_backends() if b.selectable]
        raise LscInputError(f"backend {backend.name!r} is a reference backend, compiled beside "
                            f"the others; compile for one of: {', '.join(choices)}")
    target = backend.check_target(opts.target)
    if backend.oracle(target) is None:
        raise LscInternalError(f"backend {backend.name!r} is selectable but has no support "
                               f"oracle for target {target!r}")
    chain = registry.reference_chain(backend.name)
    scheme = backend.quant_scheme(target)
    if scheme is not None and not (scheme.power_of_two and scheme.per_tensor):
        raise LscInputError(f"backend {backend.name!r} asks for quantization scheme "
                            f"{scheme.name!r}; lsc's quantizer writes power-of-two per-tensor "
                            f"INT8 only")
    if scheme is None and any(b.stage == Stage.QUANTIZED for b in chain):
        raise LscInternalError(f"backend {backend.name!r} has no quantization scheme but its "
                               f"reference chain needs a quantized model")
    return backend, target, chain


def _version() -> str:
    from lsc import __version__

    return __version__


def _options_json(opts: CompileOptions, pass_names: list[str], qcfg, backend: str,
                  target: str | None) -> dict[str, Any]:
    return {"backend": backend, "target": target,
            "backend_options": {k: v for k, v in opts.backend_options},
            "input_shapes": {k: list(v) for k, v in opts.input_shapes.items()},
            "calib": str(opts.calib) if opts.calib else None,
            "calib_method": qcfg.method, "calib_pool": opts.calib_pool,
            "calib_size": qcfg.size, "seed": opts.seed, "preprocess": opts.preprocess,
            "bias_correction": opts.bias_correction, "equalization": opts.equalization,
            "passes": pass_names, "legalize": opts.legalize,
            "silu_compensation": opts.silu_compensation, "silu_reconstruct": opts.silu_reconstruct,
            "sensitivity": opts.sensitivity,
            "reconstruct": opts.reconstruct, "reconstruct_iters": opts.reconstruct_iters,
            "refine_positions": opts.refine_positions, "exit_positions": opts.exit_positions}
