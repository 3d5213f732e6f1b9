"""The `lsc` command line: parse, call the library, print. No logic lives here."""

from __future__ import annotations

import sys
import traceback
from pathlib import Path

import click

from lsc.errors import LscError, LscInputError

_DEBUG = {"on": False}


class BackendName(click.ParamType):
    """A backend name checked against the registry when used (a plug-in installed after
    import still counts), with the installed names in the error."""

    name = "backend"

    def convert(self, value, param, ctx):
        from lsc.backends import registry

        if value not in registry.names():
            self.fail(f"unknown backend {value!r} (installed: {', '.join(registry.names())})",
                      param, ctx)
        return value


BACKEND = BackendName()


def _emit_json(obj) -> None:
    from lsc.compiler.report import dumps

    click.echo(dumps(obj), nl=False)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="lsc", prog_name="lsc")
@click.option("--debug", is_flag=True, help="Show tracebacks and near-miss details.")
def cli(debug: bool) -> None:
    """lsc: compile ONNX instance-segmentation models for DPU-class INT8 accelerators."""
    _DEBUG["on"] = _DEBUG["on"] or debug


@cli.command("compile")
@click.argument("model", type=click.Path(path_type=Path))
@click.option("-o", "--out-dir", type=click.Path(path_type=Path), default=None,
              help="Output directory (default: <model stem>.lsc beside the model).")
@click.option("--backend", type=BACKEND, default="dpu", show_default=True,
              help="Backend to compile for (see `lsc backends`); its reference backends are "
                   "compiled beside it.")
@click.option("--target", default=None,
              help="Target of the backend (default: the backend's default; see `lsc backends`).")
@click.option("--backend-option", "backend_options", multiple=True, metavar="KEY=VALUE",
              help="Option passed to the backend (repeatable; `lsc backends` lists each "
                   "backend's options).")
@click.option("--pass-option", "pass_options", multiple=True, metavar="KEY=VALUE",
              help="Option read by a pass (repeatable; docs/passes.md lists them, e.g. "
                   "attention_projection_min_cosine=0.99).")
@click.option("--input-shape", "input_shapes", multiple=True, metavar="NAME=1x3xHxW",
              help="Pin a model input's shape (repeatable).")
@click.option("--calib", type=click.Path(path_type=Path), default=None,
              help="Calibration images (folder) or arrays (.npy/.npz); default: built-in "
                   "synthetic lunar scenes.")
@click.option("--calib-method", type=click.Choice(["avis", "random", "kcenter"]), default=None,
              help="Calibration image selection (default documented in docs/calibration.md).")
@click.option("--calib-pool", type=int, default=None, help="Candidate pool size N.")
@click.option("--calib-size", type=int, default=None, help="Calibration set size K.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed for every RNG.")
@click.option("--bias-correction/--no-bias-correction", default=True, show_default=True)
@click.option("--equalization", type=click.Choice(["auto", "on", "off"]), default="auto",
              show_default=True, help="Cross-layer equalization.")
@click.option("--preprocess", default=None,
              help="Image preprocessing for --calib folders (default yolo; see "
                   "docs/calibration.md).")
@click.option("--passes", default=None, metavar="LIST",
              help="Comma-separated pass names to run instead of the default pipeline.")
@click.option("--skip-pass", "skip_passes", multiple=True, metavar="NAME",
              help="Skip a pass of the pipeline (repeatable).")
@click.option("--no-legalize", is_flag=True, help="Skip the legalizing (semantics-changing) "
              "passes, to see the fallbacks of the unmodified graph.")
@click.option("--no-silu-compensation", is_flag=True,
              help="SiLU→HardSwish without the bias compensation of the following convs.")
@click.option("--dump-after", type=click.Path(path_type=Path), default=None,
              help="Write the model after each pass into this directory.")
@click.option("--sensitivity", is_flag=True,
              help="Per-layer quantization sensitivity into report.json (see `lsc report "
                   "--sensitivity`; 2 forwards per DPU layer and held-out input).")
@click.option("--reconstruct/--no-reconstruct", default=False, show_default=True,
              help="Learn each DPU conv's int8 weight rounding layer by layer (AdaRound, "
                   "label-free, on the calibration images; docs/calibration.md).")
@click.option("--reconstruct-iters", type=int, default=None,
              help="Gradient steps per layer for --reconstruct (default: docs/calibration.md).")
@click.option("--refine-positions/--no-refine-positions", default=False, show_default=True,
              help="Output-aware fix positions: try ±1 on each position group, keep what "
                   "lowers its consumer block's error (docs/calibration.md).")
@click.option("--json", "as_json", is_flag=True, help="Print report.json instead of text.")
@click.option("--debug", is_flag=True, help="Show tracebacks and near-miss details.")
def compile_cmd(model, out_dir, backend, target, backend_options, pass_options, input_shapes, calib, calib_method, calib_pool,
                calib_size, seed, bias_correction, equalization, preprocess, passes,
                skip_passes, no_legalize, no_silu_compensation, dump_after, sensitivity,
                reconstruct, reconstruct_iters, refine_positions, as_json, debug):
    """Compile MODEL.onnx into OUT_DIR (optimized.onnx, quantized.onnx, model.xmodel, report.json)."""
    from lsc.compiler.config import CompileOptions
    from lsc.compiler.driver import compile_model
    from lsc.compiler.importer import parse_input_shapes

    _DEBUG["on"] = _DEBUG["on"] or debug
    pass_list = None
    if passes is not None:
        pass_list = tuple(p.strip() for p in passes.split(",") if p.strip())
        if not pass_list:
            raise LscInputError("--passes is empty: give a comma-separated list of pass names")
    opts = CompileOptions(
        model=model, out_dir=out_dir, backend=backend, target=target,
        backend_options=_key_values(backend_options, "--backend-option"),
        pass_options=_key_values(pass_options, "--pass-option"),
        input_shapes=parse_input_shapes(input_shapes), calib=calib, calib_method=calib_method,
        calib_pool=calib_pool, calib_size=calib_size, seed=seed,
        bias_correction=bias_correction, equalization=equalization, preprocess=preprocess,
        passes=pass_list, skip_passes=tuple(skip_passes), legalize=not no_legalize,
        silu_compensation=not no_silu_compensation, dump_after=dump_after,
        sensitivity=sensitivity, reconstruct=reconstruct, reconstruct_iters=reconstruct_iters,
        refine_positions=refine_positions, debug=_DEBUG["on"])
    log = (lambda msg: click.echo(msg, err=True)) if as_json else click.echo
    result = compile_model(opts, log=log)
    if as_json:
        _emit_json(result.report)


@cli.command("report")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print report.json.")
@click.option("--sensitivity", "show_sensitivity", is_flag=True,
              help="Print the per-layer sensitivity table, worst first (compiled with "
                   "`lsc compile --sensitivity`).")
@click.option("--plot", type=click.Path(path_type=Path), default=None, metavar="FILE.png",
              help="With --sensitivity: also plot it (needs matplotlib, the `eval` extra).")
def report_cmd(out_dir, as_json, show_sensitivity, plot):
    """Re-print the fallback report and summary of a compile output directory."""
    from lsc.compiler import report as report_io
    from lsc.compiler.summary import format_compile_summary, format_sensitivity

    report = report_io.load(out_dir)
    if plot is not None and not show_sensitivity:
        raise LscInputError("--plot draws the sensitivity analysis: add --sensitivity")
    if as_json:
        _emit_json(report)
    elif show_sensitivity:
        click.echo(format_sensitivity(report))
    else:
        click.echo(format_compile_summary(report))
    if plot is not None:
        sens = (report.get("quantization") or {}).get("sensitivity")
        if not sens:
            raise LscInputError("this compile has no sensitivity analysis: compile with "
                                "`lsc compile --sensitivity`")
        try:
            from lsc.calib.sensitivity import plot as plot_sensitivity
            import matplotlib  # noqa: F401
        except ImportError:
            raise LscInputError("--plot needs matplotlib (pip install 'lsc[eval]')") from None
        plot_sensitivity(sens, plot)
        click.echo(f"lsc: wrote {plot}", err=as_json)


@cli.command("backends")
@click.option("--json", "as_json", is_flag=True)
def backends_cmd(as_json):
    """List the installed backends (entry points "lsc.backends") and their targets."""
    from lsc.compiler.listing import backends_json, format_backends

    if as_json:
        _emit_json(backends_json())
    else:
        click.echo(format_backends())


@cli.command("targets")
@click.option("--json", "as_json", is_flag=True)
def targets_cmd(as_json):
    """List every installed backend's targets."""
    from lsc.compiler.listing import format_targets, targets_json

    if as_json:
        _emit_json(targets_json())
    else:
        click.echo(format_targets())


@cli.command("run")
@click.argument("artifact", type=click.Path(path_type=Path))
@click.option("--input", "inputs", multiple=True, required=True, type=click.Path(path_type=Path),
              help="Image (.png/.jpg), .npy or .npz input (repeatable).")
@click.option("--backend", type=BACKEND, default=None,
              help="Backend that runs it (see `lsc backends`; dpu: model.xmodel in the simulator, "
                   "ort: quantized.onnx, fp32: optimized.onnx). Default: the one that claims "
                   "the file, or the backend OUT_DIR was compiled for.")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Write every output to this .npz (stacked over inputs).")
@click.option("--json", "as_json", is_flag=True)
def run_cmd(artifact, inputs, backend, output, as_json):
    """Run a compiled artifact (model.xmodel, an .onnx, or OUT_DIR) on input files."""
    from lsc.compiler.run import format_outputs, run_artifact, save_outputs

    used, path, results = run_artifact(artifact, list(inputs), backend)
    if output is not None:
        save_outputs(output, results)
    if as_json:
        _emit_json({"backend": used, "artifact": str(path), "outputs": [
            {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in r.items()}
            for r in results], "saved": str(output) if output else None})
    else:
        click.echo(f"backend {used}: {path}")
        click.echo(format_outputs(results))
        if output is not None:
            click.echo(f"wrote {output}")


@cli.command("diff")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--inputs", type=click.Path(path_type=Path), default=None,
              help="Images/.npy/.npz (file or folder); default: held-out synthetic lunar scenes.")
@click.option("-n", "count", type=int, default=4, show_default=True, help="Number of inputs.")
@click.option("--per-layer", is_flag=True, help="Compare every DPU-subgraph tensor too.")
@click.option("--backend", type=BACKEND, default=None,
              help="Backend to check (default: the one OUT_DIR was compiled for).")
@click.option("--against", type=BACKEND, default=None,
              help="Backend to compare with (default: the backend's reference).")
@click.option("--json", "as_json", is_flag=True)
def diff_cmd(out_dir, inputs, count, per_layer, backend, against, as_json):
    """Compare a backend with its reference (dpu: the simulator vs quantized.onnx in ORT)."""
    from lsc.compiler.diff import diff_out_dir

    result = diff_out_dir(out_dir, inputs, count, per_layer, backend=backend, against=against)
    if as_json:
        _emit_json(result.to_json())
    else:
        click.echo(result.format())


@cli.command("inspect")
@click.argument("artifact", type=click.Path(path_type=Path))
@click.option("--asm", is_flag=True, help="Print the disassembly of the instruction stream.")
@click.option("--backend", type=BACKEND, default=None,
              help="Backend whose artifact it is (default: the one that claims the file).")
@click.option("--json", "as_json", is_flag=True)
def inspect_cmd(artifact, asm, backend, as_json):
    """Describe a compiled artifact (model.xmodel: sections, checksums, subgraphs, memory map,
    instruction counts)."""
    from lsc.compiler.run import resolve_artifact

    b, path = resolve_artifact(artifact, backend)
    text, as_dict = b.inspect(path, asm=asm)
    if as_json:
        _emit_json(as_dict)
    else:
        click.echo(text)


@cli.command("eval")
@click.argument("model", type=click.Path(path_type=Path))
@click.option("-o", "--out-dir", type=click.Path(path_type=Path), required=True,
              help="Writes eval.json, eval.md and predictions_lowlight.png here.")
@click.option("--test-count", type=int, default=100, show_default=True,
              help="Images of the synthetic lunar test split.")
@click.option("--data-seed", type=int, default=0, show_default=True,
              help="Dataset seed of the test split (as `lsc data lunar --seed`).")
@click.option("--calib-pool", type=int, default=None, help="Pool N of the RC/AVIS rows.")
@click.option("--calib-size", type=int, default=None, help="Set size K of the RC/AVIS rows.")
@click.option("--seeds", default="0,1,2,3,4", show_default=True, help="Random-calibration seeds.")
@click.option("--methods", default="rc,rc_bc,avis,avis_bc,default", show_default=True,
              help="Rows to compute.")
@click.option("--backends", default="ort,dpu", show_default=True)
@click.option("--bootstrap", "bootstrap", type=int, default=1000, show_default=True,
              help="Bootstrap resamples over test images for the 95 % intervals (0: none).")
@click.option("--json", "as_json", is_flag=True, help="Print eval.json instead of the table.")
def eval_cmd(model, out_dir, test_count, data_seed, calib_pool, calib_size, seeds, methods,
             backends, bootstrap, as_json):
    """Accuracy of FP32 and INT8 calibration methods on the synthetic lunar test split."""
    from lsc.compiler.evaluate import BACKENDS, METHODS, evaluate, format_table, parse_int_list, parse_names

    result = evaluate(model, out_dir, test_count=test_count, calib_pool=calib_pool,
                      calib_size=calib_size, random_seeds=parse_int_list(seeds, "--seeds"),
                      methods=parse_names(methods, METHODS, "--methods"),
                      backends=parse_names(backends, BACKENDS, "--backends"),
                      data_seed=data_seed, bootstrap_resamples=bootstrap,
                      log=lambda msg: click.echo(msg, err=True))
    if as_json:
        _emit_json(result)
    else:
        click.echo(format_table(result), nl=False)


@cli.command("criticality")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--severity", "severity_file", type=click.Path(path_type=Path), default=None,
              help="TOML severity table merged over the shipped one (docs/criticality.md).")
@click.option("--mitigations", default=None, metavar="LIST",
              help="Cumulative mitigation stages, in order (default static,tmr,edac).")
@click.option("--plot", "plot_dir", type=click.Path(path_type=Path), default=None,
              help="Write the per-block and mitigation figures here (needs the `eval` extra).")
@click.option("--csv", "csv_file", type=click.Path(path_type=Path), default=None,
              help="Write the ECSS-style worksheet (one row per block and DPU layer).")
@click.option("--remeasure", is_flag=True,
              help="Measure the CPU side again (default: reuse the record in OUT_DIR).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def criticality_cmd(out_dir, severity_file, mitigations, plot_dir, csv_file, remeasure, as_json):
    """Radiation criticality C = O x S per block, per DPU layer and global, and the cumulative
    mitigation table, for a compile OUT_DIR."""
    from lsc.analysis.report import analyze, check_outputs, format_report, to_csv, write_text

    check_outputs(csv_file, plot_dir)
    if plot_dir is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise LscInputError("--plot needs matplotlib (pip install 'lsc[eval]')") from None
    report = analyze(out_dir, severity_file, mitigations, remeasure,
                     log=lambda msg: click.echo(msg, err=True))
    if csv_file is not None:
        write_text(csv_file, to_csv(report))
    if plot_dir is not None:
        from lsc.analysis.plots import plot_all

        for path in plot_all(report, plot_dir):
            click.echo(f"lsc: wrote {path}", err=True)
    if as_json:
        _emit_json(report)
    else:
        click.echo(format_report(report), nl=False)


@cli.group("data")
def data_group():
    """Datasets."""


@data_group.command("lunar")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--train", type=int, default=0, show_default=True)
@click.option("--val", type=int, default=0, show_default=True)
@click.option("--test", type=int, default=0, show_default=True)
@click.option("--calib", type=int, default=0, show_default=True)
@click.option("--size", default="640x640", show_default=True, metavar="HxW")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--formats", default="yolo,coco", show_default=True)
@click.option("--overwrite", is_flag=True)
def data_lunar_cmd(out_dir, train, val, test, calib, size, seed, formats, overwrite):
    """Write a synthetic lunar rock/crater dataset (YOLO-seg and COCO formats)."""
    from lsc.compiler.importer import parse_hw
    from lsc.data.lunar import write_dataset

    splits = {k: v for k, v in (("train", train), ("val", val), ("test", test),
                                ("calib", calib)) if v}
    if not splits:
        raise LscInputError("give at least one of --train/--val/--test/--calib N")
    if any(v < 0 for v in splits.values()):
        raise LscInputError("split sizes must be positive")
    manifest = write_dataset(out_dir, splits, size=parse_hw(size), seed=seed,
                             formats=tuple(f.strip() for f in formats.split(",") if f.strip()),
                             overwrite=overwrite, log=click.echo)
    click.echo(f"wrote {out_dir}: " + ", ".join(f"{k} {v}" for k, v in splits.items())
               + f" ({manifest.get('generation_seconds', 0):.1f} s)")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    _DEBUG["on"] = "--debug" in argv
    try:
        cli.main(args=argv, prog_name="lsc", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("lsc: aborted", err=True)
        return 1
    except click.ClickException as exc:
        click.echo(f"lsc: error: {exc.format_message()}", err=True)
        return 2
    except LscError as exc:
        if _DEBUG["on"]:
            traceback.print_exc()
        click.echo(f"lsc: error: {_one_line(str(exc))}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        click.echo("lsc: interrupted", err=True)
        return 130
    except Exception as exc:  # an lsc bug: say so in one line unless --debug
        if _DEBUG["on"]:
            traceback.print_exc()
        click.echo(f"lsc: internal error: {type(exc).__name__}: {_one_line(str(exc))} "
                   f"(rerun with --debug for the traceback)", err=True)
        return 1
    return 0


def _key_values(items, flag: str) -> tuple[tuple[str, str], ...]:
    out = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise LscInputError(f"{flag} {item!r}: expected KEY=VALUE")
        out.append((key.strip(), value.strip()))
    return tuple(out)


def _one_line(msg: str) -> str:
    return " ".join(msg.split()) if msg else "(no message)"


def entry() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":
    entry()
