"""The `lsc` command line's group and its core commands: parse, call the library, print.
No logic lives here. Other command groups live beside this file (one module each) and
register themselves on `cli` when lsc.cli is imported."""

from __future__ import annotations

import sys
import traceback
from pathlib import Path

import click

from lsc.errors import LscError, LscInputError

_DEBUG = {"on": False}
_QUIET = {"on": False}      # --quiet: no progress bars (set per invocation by the group)


class BackendName(click.ParamType):
    """A backend name checked against the registry when used (a plug-in installed after
    import still counts), with the installed names in the error."""

    name = "backend"

    def convert(self, value, param, ctx):
        from lsc import api

        names = api.backend_names()
        if value not in names:
            self.fail(f"unknown backend {value!r} (installed: {', '.join(names)})", param, ctx)
        return value


BACKEND = BackendName()


def _emit_json(obj) -> None:
    from lsc import api

    click.echo(api.to_json(obj), nl=False)


def _progress():
    """The progress-bar decision for this invocation (lsc.ir.progress): bars on stderr when
    it is a terminal, unless --quiet; passed explicitly to the API call."""
    from lsc import api

    return api.Progress.for_terminal(quiet=_QUIET["on"])


def _set_quiet(ctx, param, value):
    if value:
        _QUIET["on"] = True
    return value


def quiet_option(f):
    """``--quiet`` on a command with long loops (the same as ``lsc --quiet CMD``)."""
    return click.option("-q", "--quiet", is_flag=True, expose_value=False, callback=_set_quiet,
                        help="No progress bars on stderr.")(f)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="lsc", prog_name="lsc")
@click.option("--debug", is_flag=True, help="Show tracebacks and near-miss details.")
@click.option("-q", "--quiet", is_flag=True,
              help="No progress bars (they are drawn on stderr only when it is a terminal).")
def cli(debug: bool, quiet: bool) -> None:
    """lsc: compile ONNX instance-segmentation models for DPU-class INT8 accelerators."""
    _DEBUG["on"] = _DEBUG["on"] or debug
    _QUIET["on"] = quiet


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
@click.option("--silu-reconstruct", type=click.Choice(["auto", "on", "off"]), default="auto",
              show_default=True,
              help="Refit the convs around SiLU→HardSwish to match the original model (auto: "
                   "when the head-branch or detection fidelity is below the threshold; "
                   "docs/passes.md).")
@click.option("--dump-after", type=click.Path(path_type=Path), default=None,
              help="Write the model after each pass into this directory.")
@click.option("--sensitivity", is_flag=True,
              help="Per-layer quantization sensitivity into report.json (see `lsc report "
                   "--sensitivity`; 2 forwards per DPU layer and held-out input).")
@click.option("--reconstruct/--no-reconstruct", default=None,
              help="Learn each DPU conv's int8 weight rounding layer by layer (AdaRound, "
                   "label-free, on the calibration images; minutes on 2 cores for a "
                   "YOLOv8n-seg). Default: on; --no-reconstruct rounds to nearest "
                   "(docs/calibration.md).")
@click.option("--reconstruct-iters", type=int, default=None,
              help="Gradient steps per layer for --reconstruct (default: docs/calibration.md).")
@click.option("--refine-positions/--no-refine-positions", default=False, show_default=True,
              help="Output-aware fix positions: try ±1 on each position group, keep what "
                   "lowers its consumer block's error (docs/calibration.md).")
@click.option("--exit-positions/--no-exit-positions", default=None,
              help="Place each DPU exit's fix position on the error of what the CPU makes "
                   "of it (a YOLO head's scores and boxes), not on its own rounding. "
                   "Default: on (docs/calibration.md).")
@click.option("--json", "as_json", is_flag=True, help="Print report.json instead of text.")
@click.option("--debug", is_flag=True, help="Show tracebacks and near-miss details.")
@quiet_option
def compile_cmd(model, out_dir, backend, target, backend_options, pass_options, input_shapes, calib, calib_method, calib_pool,
                calib_size, seed, bias_correction, equalization, preprocess, passes,
                skip_passes, no_legalize, no_silu_compensation, silu_reconstruct, dump_after, sensitivity,
                reconstruct, reconstruct_iters, refine_positions, exit_positions, as_json, debug):
    """Compile MODEL.onnx into OUT_DIR (optimized.onnx, quantized.onnx, model.xmodel, report.json)."""
    from lsc import api

    _DEBUG["on"] = _DEBUG["on"] or debug
    log = (lambda msg: click.echo(msg, err=True)) if as_json else click.echo
    result = api.compile(
        model, out_dir, log=log, progress=_progress(), passes=passes, backend=backend,
        target=target, backend_options=_key_values(backend_options, "--backend-option"),
        pass_options=_key_values(pass_options, "--pass-option"), input_shapes=input_shapes,
        calib=calib, calib_method=calib_method, calib_pool=calib_pool, calib_size=calib_size,
        seed=seed, bias_correction=bias_correction, equalization=equalization,
        preprocess=preprocess, skip_passes=skip_passes, legalize=not no_legalize,
        silu_compensation=not no_silu_compensation, silu_reconstruct=silu_reconstruct,
        dump_after=dump_after,
        sensitivity=sensitivity, reconstruct=reconstruct, reconstruct_iters=reconstruct_iters,
        refine_positions=refine_positions, exit_positions=exit_positions,
        debug=_DEBUG["on"])
    if as_json:
        _emit_json(result.report)


@cli.command("report")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print report.json (with --layers: the rows).")
@click.option("--sensitivity", "show_sensitivity", is_flag=True,
              help="Print the per-layer sensitivity table, worst first (compiled with "
                   "`lsc compile --sensitivity`).")
@click.option("--layers", "show_layers", is_flag=True,
              help="One row per DPU layer: op, shapes, fix positions, MACs, cycles, "
                   "utilization, parameter and workspace bytes, live range, output error "
                   "(docs/predict.md).")
@click.option("--csv", "as_csv", is_flag=True, help="With --layers: print CSV.")
@click.option("--sort", "sort_key", default=None, metavar="KEY",
              help="With --layers: order rows by KEY (order, name, op, macs, cycles, "
                   "utilization, param_bytes, workspace_bytes, live, error; numbers largest "
                   "first).")
@click.option("--plot", type=click.Path(path_type=Path), default=None, metavar="FILE.png",
              help="With --sensitivity or --layers (cycles and bytes per layer): also plot it "
                   "(needs matplotlib, the `eval` extra).")
def report_cmd(out_dir, as_json, show_sensitivity, show_layers, as_csv, sort_key, plot):
    """Re-print the fallback report and summary of a compile output directory (--layers: the
    per-layer view of its DPU binary)."""
    from lsc import api
    from lsc.ir.extras import require

    if show_layers and show_sensitivity:
        raise LscInputError("--layers and --sensitivity are two views: give one")
    if (as_csv or sort_key is not None) and not show_layers:
        raise LscInputError("--csv and --sort apply to --layers")
    if as_csv and as_json:
        raise LscInputError("--csv and --json: give one")
    if plot is not None and not (show_sensitivity or show_layers):
        raise LscInputError("--plot draws the sensitivity analysis or the layers: add "
                            "--sensitivity or --layers")
    if plot is not None:
        require("eval", "matplotlib", "--plot")
    result = api.read(out_dir)
    if plot is not None and show_sensitivity and not result.sensitivity:
        raise LscInputError("this compile has no sensitivity analysis: compile with "
                            "`lsc compile --sensitivity`")
    table = api.layers(out_dir).sorted(sort_key or "order") if show_layers else None
    if plot is not None:                  # drawn (atomically) before anything is printed
        table.plot(plot) if table is not None else result.plot_sensitivity(plot)
    if table is not None:
        if as_json:
            _emit_json(table.to_json())
        else:
            click.echo(table.to_csv() if as_csv else table.format(), nl=not as_csv)
    elif as_json:
        _emit_json(dict(result.report))
    elif show_sensitivity:
        click.echo(result.format_sensitivity())
    else:
        click.echo(result.format_summary())
    if plot is not None:
        click.echo(f"lsc: wrote {plot}", err=as_json or as_csv)


@cli.command("backends")
@click.option("--json", "as_json", is_flag=True)
def backends_cmd(as_json):
    """List the installed backends (entry points "lsc.backends") and their targets."""
    from lsc import api

    if as_json:
        _emit_json(api.backends())
    else:
        click.echo(api.format_backends())


@cli.command("targets")
@click.option("--json", "as_json", is_flag=True)
def targets_cmd(as_json):
    """List every installed backend's targets."""
    from lsc import api

    if as_json:
        _emit_json(api.targets())
    else:
        click.echo(api.format_targets())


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
    from lsc import api

    result = api.run(artifact, list(inputs), backend)
    if output is not None:
        result.save(output)
    if as_json:
        _emit_json({"backend": result.backend, "artifact": str(result.artifact), "outputs": [
            {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in r.items()}
            for r in result.outputs], "saved": str(output) if output else None})
    else:
        click.echo(f"backend {result.backend}: {result.artifact}")
        click.echo(result.format())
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
@quiet_option
def diff_cmd(out_dir, inputs, count, per_layer, backend, against, as_json):
    """Compare a backend with its reference (dpu: the simulator vs quantized.onnx in ORT)."""
    from lsc import api

    result = api.diff(out_dir, inputs, count, per_layer, backend=backend, against=against,
                      progress=_progress())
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
    from lsc import api

    info = api.inspect(artifact, backend, asm=asm)
    if as_json:
        _emit_json(info.data)
    else:
        click.echo(info.text)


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
@quiet_option
def eval_cmd(model, out_dir, test_count, data_seed, calib_pool, calib_size, seeds, methods,
             backends, bootstrap, as_json):
    """Accuracy of FP32 and INT8 calibration methods on the synthetic lunar test split."""
    from lsc import api

    result = api.evaluate(model, out_dir, test_count=test_count, calib_pool=calib_pool,
                          calib_size=calib_size, seeds=seeds, methods=methods,
                          backends=backends, data_seed=data_seed, bootstrap=bootstrap,
                          log=lambda msg: click.echo(msg, err=True), progress=_progress())
    if as_json:
        _emit_json(result)
    else:
        click.echo(api.format_eval(result), nl=False)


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
@click.option("--measured", "measured_db", type=click.Path(path_type=Path), default=None,
              metavar="DB", help="An `lsc inject run` campaign database on this binary: its "
                                 "measured outcomes set the DPU blocks' and layers' severity.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def criticality_cmd(out_dir, severity_file, mitigations, plot_dir, csv_file, remeasure,
                    measured_db, as_json):
    """Radiation criticality C = O x S per block, per DPU layer and global, and the cumulative
    mitigation table, for a compile OUT_DIR."""
    from lsc import api

    result = api.criticality(out_dir, severity=severity_file, mitigations=mitigations,
                             remeasure=remeasure, csv=csv_file, plot=plot_dir,
                             measured=measured_db, log=lambda msg: click.echo(msg, err=True))
    for path in result.plots:
        click.echo(f"lsc: wrote {path}", err=True)
    if as_json:
        _emit_json(result.report)
    else:
        click.echo(result.format(), nl=False)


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
    from lsc import api

    splits = {k: v for k, v in (("train", train), ("val", val), ("test", test),
                                ("calib", calib)) if v}
    if not splits:
        raise LscInputError("give at least one of --train/--val/--test/--calib N")
    if any(v < 0 for v in splits.values()):
        raise LscInputError("split sizes must be positive")
    manifest = api.write_lunar_dataset(out_dir, splits, size=size, seed=seed, formats=formats,
                                       overwrite=overwrite, log=click.echo)
    seconds = (manifest.get("generation_seconds") or {}).get("total", 0.0)
    click.echo(f"wrote {out_dir}: " + ", ".join(f"{k} {v}" for k, v in splits.items())
               + f" ({seconds:.1f} s)")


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

