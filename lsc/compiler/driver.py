"""The compile driver: runs the stages in order and writes OUT_DIR atomically.

import → passes (optimized.onnx) → partition (fallback report) → calibration + INT8
quantization (quantized.onnx) → DPU backend (model.xmodel) → report.json. Every flag and
input is validated before anything is written; the output directory appears only when every
stage succeeded (lsc.compiler.outdir).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import onnx

from lsc.compiler import report as report_io
from lsc.compiler.config import CompileOptions
from lsc.compiler.importer import import_model, model_summary
from lsc.compiler.outdir import atomic_dir, check_destination
from lsc.errors import LscInputError
from lsc.passes.base import PassContext, PassManager, build_pipeline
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


def compile_model(opts: CompileOptions, log: Callable[[str], None] = print) -> CompileResult:
    from lsc.backends.dpu.arch import arch_from_data
    from lsc.backends.dpu.backend import DpuBackend
    from lsc.backends.dpu.target import load_target
    from lsc.calib.quantize import QuantConfig, quantize
    from lsc.calib.sources import open_source
    from lsc.compiler.fallback_report import format_report
    from lsc.passes.partition import dpu_nodes, partition

    opts.validate()
    out_dir = opts.resolved_out_dir()
    check_destination(out_dir)
    pass_names = select_passes(list(opts.passes) if opts.passes else None,
                               list(opts.skip_passes), opts.legalize)
    target = load_target(opts.target)
    size = opts.calib_size or min(DEFAULT_CALIB_SIZE, opts.calib_pool or DEFAULT_CALIB_SIZE)
    synthetic_pool = opts.calib_pool or max(DEFAULT_CALIB_POOL, 2 * size)
    qcfg = QuantConfig(method=opts.calib_method or DEFAULT_CALIB_METHOD, size=size,
                       seed=opts.seed, bias_correction=opts.bias_correction,
                       equalization=opts.equalization)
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

    ctx = PassContext(fidelity_source=source, fidelity_samples=opts.fidelity_samples,
                      options={"silu_compensation": opts.silu_compensation},
                      debug=opts.debug, log=log)
    manager = PassManager(build_pipeline(pass_names), dump_after=opts.dump_after)
    log("lsc: passes")
    optimized = stages.timed("passes", manager.run, imported.model, ctx)

    part = stages.timed("partition", partition, optimized, target)
    part_json = part.to_json()
    log(format_report(part_json))

    log(f"lsc: calibrating ({qcfg.method}, K={size} of {len(source)}) and quantizing")
    qres = stages.timed("quantize", quantize, optimized, dpu_nodes(part), source, qcfg, log)

    backend = DpuBackend(arch_from_data(target.data, target.name))
    xmodel, dpu_json = stages.timed("dpu", backend.compile, qres.model, part_json)
    log(f"lsc: DPU binary {len(xmodel)} bytes, {dpu_json['instruction_count']} instructions, "
        f"estimated {dpu_json['estimated_latency']['latency_ms']:.2f} ms on {target.name}")

    report: dict[str, Any] = {
        "schema_version": report_io.SCHEMA_VERSION,
        "lsc_version": _version(),
        "target": target.name,
        "model": model_json,
        "options": _options_json(opts, pass_names, qcfg),
        "passes": [r.to_json() for r in manager.records],
        "optimized": model_summary(optimized),
        "partition": part_json,
        **qres.report_sections,
        "backends": {"dpu": dpu_json},
    }
    with atomic_dir(out_dir) as tmp:
        onnx.save(optimized, str(tmp / "optimized.onnx"))
        onnx.save(qres.model, str(tmp / "quantized.onnx"))
        (tmp / "model.xmodel").write_bytes(xmodel)
        report["stage_seconds"] = stages.seconds
        (tmp / report_io.REPORT_NAME).write_text(report_io.dumps(report))
    log(f"lsc: wrote {out_dir}/ (optimized.onnx, quantized.onnx, model.xmodel, report.json)")
    return CompileResult(out_dir, report)


def _version() -> str:
    from lsc import __version__

    return __version__


def _options_json(opts: CompileOptions, pass_names: list[str], qcfg) -> dict[str, Any]:
    return {"input_shapes": {k: list(v) for k, v in opts.input_shapes.items()},
            "calib": str(opts.calib) if opts.calib else None,
            "calib_method": qcfg.method, "calib_pool": opts.calib_pool,
            "calib_size": qcfg.size, "seed": opts.seed, "preprocess": opts.preprocess,
            "bias_correction": opts.bias_correction, "equalization": opts.equalization,
            "passes": pass_names, "legalize": opts.legalize,
            "silu_compensation": opts.silu_compensation}
