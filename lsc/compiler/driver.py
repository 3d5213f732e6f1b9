"""The compile driver: runs the stages in order and writes OUT_DIR atomically.

import → passes (optimized.onnx) → partition → calibration + quantization (quantized.onnx)
→ DPU backend (model.xmodel) → report.json. Every input is validated before anything is
written; the output directory appears only when every stage succeeded.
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
from lsc.passes.base import PassContext, PassManager, build_pipeline
from lsc.passes.pipeline import select_passes


@dataclass
class CompileResult:
    out_dir: Path
    report: dict[str, Any]


def _fidelity_source(opts: CompileOptions, model: onnx.ModelProto):
    from lsc.calib.sources import open_source

    return open_source(opts.calib, model, preprocess=opts.preprocess, seed=opts.seed,
                       pool=opts.calib_pool)


def compile_model(opts: CompileOptions, log: Callable[[str], None] = print) -> CompileResult:
    opts.validate()
    out_dir = opts.resolved_out_dir()
    check_destination(out_dir)
    pass_names = select_passes(list(opts.passes) if opts.passes else None,
                               list(opts.skip_passes), opts.legalize)
    stage_seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    imported = import_model(opts.model, opts.input_shapes)
    stage_seconds["import"] = time.perf_counter() - t0
    log(f"lsc: imported {opts.model} (opset {imported.source_opset}"
        + (f" → {imported.opset}" if imported.opset != imported.source_opset else "")
        + f", {len(imported.model.graph.node)} nodes)")

    source = _fidelity_source(opts, imported.model)
    log(f"lsc: calibration source: {source.describe()}")

    t0 = time.perf_counter()
    ctx = PassContext(fidelity_source=source, fidelity_samples=opts.fidelity_samples,
                      options={"silu_compensation": opts.silu_compensation},
                      debug=opts.debug, log=log)
    manager = PassManager(build_pipeline(pass_names), dump_after=opts.dump_after)
    optimized = manager.run(imported.model, ctx)
    stage_seconds["passes"] = time.perf_counter() - t0

    report: dict[str, Any] = {
        "schema_version": report_io.SCHEMA_VERSION,
        "lsc_version": _version(),
        "target": opts.target,
        "model": {"path": str(opts.model), "sha256": imported.sha256,
                  "source_opset": imported.source_opset, "opset": imported.opset,
                  **model_summary(imported.model)},
        "options": _options_json(opts, pass_names),
        "passes": [r.to_json() for r in manager.records],
        "optimized": model_summary(optimized),
    }

    with atomic_dir(out_dir) as tmp:
        onnx.save(optimized, str(tmp / "optimized.onnx"))
        report["stage_seconds"] = {k: round(v, 4) for k, v in stage_seconds.items()}
        (tmp / report_io.REPORT_NAME).write_text(report_io.dumps(report))
    log(f"lsc: wrote {out_dir}")
    return CompileResult(out_dir, report)


def _version() -> str:
    from lsc import __version__

    return __version__


def _options_json(opts: CompileOptions, pass_names: list[str]) -> dict[str, Any]:
    return {"input_shapes": {k: list(v) for k, v in opts.input_shapes.items()},
            "calib": str(opts.calib) if opts.calib else None,
            "calib_method": opts.calib_method, "calib_pool": opts.calib_pool,
            "calib_size": opts.calib_size, "seed": opts.seed,
            "bias_correction": opts.bias_correction, "equalization": opts.equalization,
            "passes": pass_names, "legalize": opts.legalize}
