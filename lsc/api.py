"""The public Python API (docs/api.md); the command line stands on it.

Every ``lsc`` command is a thin printer over one function here, so a build script or a
robot's node gets exactly what the terminal gets: the same artifacts, the same objects and
the same one-line ``LscInputError`` messages (the CLI prints them as ``lsc: error: ...``,
exit 2).

- ``compile(model, out_dir=None, **options) -> CompileResult`` (``lsc compile``);
  ``read(out_dir) -> CompileResult`` reads a compile output directory back;
- ``load(out_dir_or_artifact, backend=None) -> Runner`` (``run(feeds)`` / ``__call__``) for
  every installed backend, through the registry; ``run(...)`` (``lsc run``);
- ``diff(out_dir, ...) -> DiffReport`` (``lsc diff``), ``evaluate(model, out_dir, ...)``
  (``lsc eval``), ``inspect(...)`` (``lsc inspect``), ``criticality(...)``
  (``lsc criticality``), ``backends()`` / ``targets()``, ``write_lunar_dataset(...)``;
- post-processing: ``yoloseg_postprocessor(outputs, input_hw)`` builds the
  ``lsc.tasks.yoloseg.YoloSegPostprocessor`` for a model's raw outputs (→ ``Detections``);
  ``profile(out_dir)`` (``lsc profile``), ``inject(out_dir, ...)`` / ``inject_report(db)``
  (``lsc inject run`` / ``report``), ``predict(out_dir, images)`` (``lsc predict``), ``layers(out_dir)`` (``lsc report
  --layers``); ``scene(seed, size)`` a built-in synthetic lunar scene, ``image_feed(runner, image)`` its
  network input.

``import lsc`` stays cheap: this module imports only lsc.errors and the typed partition at
load time; everything else is imported by the function that needs it. Long loops draw
progress bars when given ``progress=True`` (or an ``lsc.ir.progress.Progress``).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from lsc.errors import LscError, LscInputError, LscInternalError
from lsc.ir.partition import Device, Fallback, PartitionResult
from lsc.ir.progress import Progress, as_progress

if TYPE_CHECKING:
    import numpy as np

    from lsc.backends.base import Runner
    from lsc.backends.compare import DiffReport
    from lsc.compiler.layers import LayerTable
    from lsc.compiler.predict import PredictResult
    from lsc.data.lunar import Scene
    from lsc.tasks.yoloseg import YoloSegPostprocessor

Log = Callable[[str], None]

#: Types re-exported from the layers below, imported on first use (name → module).
_LAZY = {
    "Runner": "lsc.backends.base",
    "TensorSpec": "lsc.backends.base",
    "DiffReport": "lsc.backends.compare",
    "Detections": "lsc.tasks.yoloseg",
    "YoloSegPostprocessor": "lsc.tasks.yoloseg",
    "Scene": "lsc.data.lunar",
    "PredictResult": "lsc.compiler.predict",
    "LayerTable": "lsc.compiler.layers",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lsc.api' has no attribute {name!r}")


def _quiet(_msg: str) -> None:
    return None


# ---------------------------------------------------------------- compile


@dataclass(frozen=True)
class CompileResult:
    """A compile output directory: its files, report.json parsed, and the partition.

    ``artifacts``: backend name → the files it wrote (absolute paths; the backend chosen
    for the compile and its reference chain, e.g. dpu → model.xmodel, ort →
    quantized.onnx, fp32 → optimized.onnx). ``report``: report.json as written
    (docs/report-schema.md; read it, do not modify it). ``partition``: the typed
    ``PartitionResult`` (subgraphs, fallbacks, node devices)."""

    out_dir: Path
    backend: str
    target: str | None
    artifacts: Mapping[str, tuple[Path, ...]]
    report: Mapping[str, Any]
    partition: PartitionResult

    @property
    def report_path(self) -> Path:
        from lsc.compiler.report import REPORT_NAME

        return self.out_dir / REPORT_NAME

    @property
    def fallbacks(self) -> tuple[Fallback, ...]:
        """The nodes left on the CPU, each with its rule and one-line reason."""
        return self.partition.fallbacks

    @property
    def dpu_mac_fraction(self) -> float:
        return self.partition.dpu_mac_fraction

    def load(self, backend: str | None = None) -> "Runner":
        """``load(self.out_dir, backend)``: a runner of one of the compiled artifacts."""
        return load(self.out_dir, backend)

    def format_summary(self) -> str:
        """The text ``lsc report OUT_DIR`` prints."""
        from lsc.compiler.summary import format_compile_summary

        return format_compile_summary(dict(self.report))

    def format_sensitivity(self) -> str:
        """The text ``lsc report OUT_DIR --sensitivity`` prints."""
        from lsc.compiler.summary import format_sensitivity

        return format_sensitivity(dict(self.report))

    @property
    def sensitivity(self) -> Mapping[str, Any] | None:
        """report.json's per-layer sensitivity analysis (``compile(..., sensitivity=True)``)."""
        return (self.report.get("quantization") or {}).get("sensitivity")

    def plot_sensitivity(self, path: str | Path) -> None:
        """Draw the sensitivity analysis (matplotlib, the ``eval`` extra)."""
        from lsc.calib.sensitivity import plot as plot_sensitivity
        from lsc.ir.extras import require

        require("eval", "matplotlib", "--plot")
        if not self.sensitivity:
            raise LscInputError("this compile has no sensitivity analysis: compile with "
                                "`lsc compile --sensitivity`")
        plot_sensitivity(self.sensitivity, Path(path))

    @classmethod
    def from_report(cls, out_dir: str | Path, report: dict[str, Any]) -> "CompileResult":
        out_dir = Path(out_dir)
        artifacts = {name: tuple(out_dir / f for f in entry.get("files", ()))
                     for name, entry in report.get("artifacts", {}).items()}
        return cls(out_dir=out_dir, backend=report["backend"], target=report.get("target"),
                   artifacts=artifacts, report=report,
                   partition=PartitionResult.from_json(report["partition"]))


def _option_fields() -> dict[str, dataclasses.Field]:
    from lsc.compiler.config import CompileOptions

    return {f.name: f for f in dataclasses.fields(CompileOptions)
            if f.init and f.name not in ("model", "out_dir")}


def _pairs(value, flag: str) -> tuple[tuple[str, str], ...]:
    """KEY=VALUE options as a mapping or a sequence of pairs → ordered (str, str) pairs."""
    items = value.items() if isinstance(value, Mapping) else value
    out = []
    for item in items:
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise LscInputError(f"{flag} {item!r}: expected KEY=VALUE")
        out.append((str(item[0]), str(item[1])))
    return tuple(out)


def _passes(value) -> tuple[str, ...] | None:
    if value is None:
        return None
    names = value.split(",") if isinstance(value, str) else list(value)
    names = tuple(str(p).strip() for p in names if str(p).strip())
    if not names:
        raise LscInputError("--passes is empty: give a comma-separated list of pass names")
    return names


def _input_shapes(value) -> dict[str, tuple[int, ...]]:
    from lsc.compiler.importer import parse_input_shapes

    if isinstance(value, Mapping):
        value = [f"{k}={'x'.join(str(int(d)) for d in v)}" for k, v in value.items()]
    return parse_input_shapes(list(value))


def _compile_options(model: str | Path, out_dir: str | Path | None, options: dict[str, Any]):
    from lsc.compiler.config import CompileOptions

    known = _option_fields()
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise LscInputError(f"unknown compile option {unknown[0]!r} (known: "
                            f"{', '.join(sorted(known))})")
    opts = {k: v for k, v in options.items() if v is not None}   # None: the default
    if "passes" in opts:
        opts["passes"] = _passes(opts["passes"])
    for key, flag in (("backend_options", "--backend-option"), ("pass_options", "--pass-option")):
        if key in opts:
            opts[key] = _pairs(opts[key], flag)
    if "input_shapes" in opts:
        opts["input_shapes"] = _input_shapes(opts["input_shapes"])
    for key in ("calib", "dump_after"):
        if opts.get(key) is not None:
            opts[key] = Path(opts[key])
    if "skip_passes" in opts:
        opts["skip_passes"] = tuple(opts["skip_passes"])
    return CompileOptions(model=Path(model), out_dir=None if out_dir is None else Path(out_dir),
                          **opts)


def compile(model: str | Path, out_dir: str | Path | None = None, *, log: Log | None = None,
            progress: Progress | bool = False, **options: Any) -> CompileResult:
    """Compile ``model`` (.onnx) into ``out_dir`` (default ``<model stem>.lsc`` beside it).

    ``options`` are ``lsc compile``'s flags by their Python names (``lsc compile --help``;
    the full list is ``lsc.compiler.config.CompileOptions``): ``backend="dpu"``,
    ``target``, ``backend_options`` / ``pass_options`` (mapping or KEY, VALUE pairs),
    ``input_shapes`` ({name: shape} or ``["images=1x3x640x640"]``), ``calib`` (folder or
    .npy/.npz), ``calib_method``, ``calib_pool``, ``calib_size``, ``seed``,
    ``bias_correction``, ``equalization``, ``preprocess``, ``passes`` (list or comma
    string), ``skip_passes``, ``legalize``, ``silu_compensation``, ``silu_reconstruct``, ``dump_after``,
    ``sensitivity``, ``reconstruct``, ``reconstruct_iters``, ``refine_positions``, ``exit_positions``.
    ``log`` receives the stage lines (default: silent). The directory appears only when
    every stage succeeded."""
    from lsc.compiler.driver import compile_model

    opts = _compile_options(model, out_dir, options)
    res = compile_model(opts, log=log or _quiet, progress=as_progress(progress))
    return CompileResult.from_report(res.out_dir, res.report)


def read(out_dir: str | Path) -> CompileResult:
    """A compile output directory read back (report.json checked as ``lsc report`` does)."""
    from lsc.compiler import report as report_io

    return CompileResult.from_report(out_dir, report_io.load(out_dir))


# ---------------------------------------------------------------- run


def load(out_dir_or_artifact: str | Path, backend: str | None = None) -> "Runner":
    """A ``Runner`` of a compiled artifact: ``runner.run(feeds)`` or ``runner(feeds)`` with
    {input name: array} → {output name: array}; ``runner.inputs`` gives the input specs.

    An OUT_DIR gives ``backend``'s artifact (default: the backend it was compiled for;
    ``"ort"``: quantized.onnx in ONNX Runtime, ``"fp32"``: optimized.onnx); a file goes to
    the backend that claims it (``model.xmodel``: the DPU simulator). Any installed
    backend (``backends()``) works, plug-ins included."""
    from lsc.compiler.run import resolve_artifact

    b, path = resolve_artifact(Path(out_dir_or_artifact), backend)
    return b.load(path)


@dataclass(frozen=True)
class RunResult:
    """What ``run`` returns: the backend used, the artifact file and, per input feed, every
    output by name."""

    backend: str
    artifact: Path
    outputs: tuple[dict[str, "np.ndarray"], ...]

    def format(self) -> str:
        """One line per input and output (dtype, shape, min, max, mean), as ``lsc run``."""
        from lsc.compiler.run import format_outputs

        return format_outputs(list(self.outputs))

    def save(self, path: str | Path) -> None:
        """Every output stacked over the inputs into one .npz (written atomically)."""
        from lsc.compiler.run import save_outputs

        save_outputs(Path(path), list(self.outputs))


def run(artifact: str | Path, inputs: Sequence[str | Path], backend: str | None = None
        ) -> RunResult:
    """Run ``artifact`` (a file or OUT_DIR, as ``load``) on input files: images (.png/.jpg,
    letterboxed to the input), .npy or .npz (a stack gives several feeds)."""
    from lsc.compiler.run import run_artifact

    used, path, results = run_artifact(Path(artifact), [Path(p) for p in inputs], backend)
    return RunResult(used, path, tuple(results))


@dataclass(frozen=True)
class Inspection:
    """``lsc inspect``: the backend that read the artifact, its text and JSON descriptions."""

    backend: str
    artifact: Path
    text: str
    data: Mapping[str, Any]


def inspect(artifact: str | Path, backend: str | None = None, asm: bool = False) -> Inspection:
    """Describe a compiled artifact (model.xmodel: sections, checksums, subgraphs, memory
    map, instruction counts; ``asm``: the disassembly too)."""
    from lsc.compiler.run import resolve_artifact

    b, path = resolve_artifact(Path(artifact), backend)
    text, data = b.inspect(path, asm=asm)
    return Inspection(b.name, path, text, data)


def predict(out_dir: str | Path, images: Sequence[str | Path] = (), *, sample: bool = False,
            backend: str | None = None, conf: float = 0.25, iou: float = 0.7,
            save_dir: str | Path | None = None, warn: Log | None = None,
            keep_masks: bool = True) -> "PredictResult":
    """``lsc predict``: OUT_DIR's deployed pipeline (letterbox, ``backend``'s artifact, YOLO-seg
    post-processing with masks at each image's resolution) on ``images`` (files or folders;
    ``sample`` adds the bundled lunar scene). Unreadable files are skipped (``warn`` is told);
    with ``save_dir`` an overlay PNG and a detections JSON per image are written."""
    from lsc.compiler.predict import predict as _predict
    from lsc.compiler.predict import sample_path

    paths = [Path(p) for p in images] + ([sample_path()] if sample else [])
    return _predict(Path(out_dir), paths, backend=backend, conf=conf, iou=iou, warn=warn,
                    save_dir=None if save_dir is None else Path(save_dir), keep_masks=keep_masks)


def layers(out_dir: str | Path, backend: str | None = None) -> "LayerTable":
    """``lsc report --layers``: one row per DPU layer (op, shapes, fix positions, MACs,
    cycles, utilization, bytes, live range, sensitivity error) of OUT_DIR's binary."""
    from lsc.compiler.layers import layer_table

    return layer_table(Path(out_dir), backend)


# ---------------------------------------------------------------- compare, evaluate


def diff(out_dir: str | Path, inputs: str | Path | None = None, n: int = 4,
         per_layer: bool = False, seed: int = 0, backend: str | None = None,
         against: str | None = None, progress: Progress | bool = False) -> "DiffReport":
    """Run a backend (default: the one OUT_DIR was compiled for) and its reference (default:
    the backend's ``reference``; dpu → ort) on the same ``n`` inputs (files, a folder, or
    held-out synthetic scenes) and compare every output (``DiffReport.bit_exact``,
    ``.outputs``, ``.format()``, ``.to_json()``)."""
    from lsc.compiler.diff import diff_out_dir

    return diff_out_dir(out_dir, inputs, n, per_layer, seed=seed, backend=backend,
                        against=against, progress=as_progress(progress))


def evaluate(model: str | Path, out_dir: str | Path, *, test_count: int = 100,
             data_seed: int = 0, calib_pool: int | None = None, calib_size: int | None = None,
             seeds: str | Sequence[int] = (0, 1, 2, 3, 4), methods: str | Sequence[str] | None = None,
             backends: str | Sequence[str] | None = None, bootstrap: int = 1000,
             log: Log | None = None, progress: Progress | bool = False) -> dict[str, Any]:
    """``lsc eval``: accuracy of FP32 and the INT8 calibration rows on the synthetic lunar
    test split; writes eval.json, eval.md and predictions_lowlight.png into ``out_dir`` and
    returns eval.json's content. ``seeds`` / ``methods`` / ``backends`` take lists or the
    CLI's comma strings (default: every method row, backends ort and dpu). Needs the
    ``eval`` extra (matplotlib), checked before any work."""
    from lsc.compiler import evaluate as ev
    from lsc.ir.extras import require

    seed_list = ev.parse_int_list(seeds, "--seeds") if isinstance(seeds, str) else tuple(seeds)
    method_list = _names(methods, ev.METHODS, "--methods")
    backend_list = _names(backends, ev.BACKENDS, "--backends")
    require("eval", "matplotlib", "lsc eval (predictions_lowlight.png)")
    return ev.evaluate(model, out_dir, test_count=test_count, calib_pool=calib_pool,
                       calib_size=calib_size, random_seeds=seed_list, methods=method_list,
                       backends=backend_list, data_seed=data_seed,
                       bootstrap_resamples=bootstrap, log=log or _quiet,
                       progress=as_progress(progress))


def _names(value, allowed: Sequence[str], flag: str) -> tuple[str, ...]:
    from lsc.compiler.evaluate import parse_names

    if value is None:
        return tuple(allowed)
    return parse_names(value if isinstance(value, str) else ",".join(value), allowed, flag)


def format_eval(result: Mapping[str, Any]) -> str:
    """The table ``lsc eval`` prints (eval.md)."""
    from lsc.compiler.evaluate import format_table

    return format_table(dict(result))


# ---------------------------------------------------------------- analysis


@dataclass(frozen=True)
class Criticality:
    """``lsc criticality``: the report (JSON-ready), and the files written beside it."""

    report: Mapping[str, Any]
    csv: Path | None = None
    plots: tuple[Path, ...] = ()

    def format(self) -> str:
        from lsc.analysis.report import format_report

        return format_report(dict(self.report))


def criticality(out_dir: str | Path, *, severity: str | Path | None = None,
                mitigations: str | None = None, remeasure: bool = False,
                csv: str | Path | None = None, plot: str | Path | None = None,
                measured: str | Path | None = None, log: Log | None = None) -> Criticality:
    """Radiation criticality C = O x S per block, DPU layer and global, and the cumulative
    mitigation table (docs/criticality.md); ``csv``: write the worksheet there, ``plot``: the
    figures into that folder (the ``eval`` extra); ``measured``: an ``lsc inject`` campaign
    database on the same binary whose measured outcomes set the DPU blocks' and layers'
    severity. Destinations and extras are checked before any work."""
    from lsc.analysis.report import analyze, check_outputs, to_csv, write_text
    from lsc.ir.extras import require

    csv = None if csv is None else Path(csv)
    plot = None if plot is None else Path(plot)
    check_outputs(csv, plot)
    if plot is not None:
        require("eval", "matplotlib", "--plot")
    table = None
    if measured is not None:
        from lsc.inject.report import measured_severity, summarize

        table = measured_severity(summarize(Path(measured)), str(measured))
    report = analyze(Path(out_dir), None if severity is None else Path(severity), mitigations,
                     remeasure, log=log or _quiet, measured=table)
    if csv is not None:
        write_text(csv, to_csv(report))
    plots: tuple[Path, ...] = ()
    if plot is not None:
        from lsc.analysis.plots import plot_all

        plots = tuple(plot_all(report, plot))
    return Criticality(report, csv, plots)


@dataclass(frozen=True)
class Profile:
    """``lsc profile``: the frame latency and energy report (JSON-ready, docs/profile.md)."""

    report: Mapping[str, Any]

    def format(self) -> str:
        from lsc.analysis.profile import format_text

        return format_text(dict(self.report))


def profile(out_dir: str | Path, *, cpu_scale: str = "instructions", remeasure: bool = False,
            log: Log | None = None) -> Profile:
    """Frame latency, FPS, DPU:CPU time ratio and energy per frame of OUT_DIR's binary beside
    the reference system's 309 ms / 5.7 W / 1.76 J (docs/profile.md). ``cpu_scale``:
    ``instructions`` (callgrind counts × the Cortex-A53's IPC range), ``none`` or ``LO:HI``
    (measured host time × that factor range)."""
    from lsc.analysis.profile import parse_scaling
    from lsc.analysis.profile import profile as _profile

    scaling = parse_scaling(cpu_scale)
    return Profile(_profile(Path(out_dir), scaling, remeasure, log=log or _quiet))


@dataclass(frozen=True)
class Campaign:
    """``lsc inject run`` / ``lsc inject report``: a campaign database's outcome tables
    (JSON-ready, docs/faults.md) and the plots drawn from it."""

    db: Path
    summary: Mapping[str, Any]
    plots: tuple[Path, ...] = ()

    def format(self) -> str:
        from lsc.inject.report import format_text

        return format_text(dict(self.summary))


def inject(out_dir: str | Path, *, db: str | Path | None = None, resume: bool = False,
           n: int | None = None, margin: float | None = None, confidence: float = 0.95,
           seed: int = 0, strata: str = "storage", storages: str | None = None,
           fault_model: str = "seu", frames: int = 2, snapshots: int = 24, box_iou: float = 0.5,
           mask_tol: float = 0.1, conf: float = 0.25, due_cycles: float = 2.0,
           mitigations: str | None = None, workers: int = 1, executor: str = "local",
           address: str | None = None, log: Log | None = None,
           progress: Progress | bool = False, tmr_ranking: str | None = None) -> Campaign:
    """``lsc inject run``: a fault-injection campaign on OUT_DIR's binary (docs/faults.md),
    recorded in ``db`` (default OUT_DIR/inject.db; ``resume`` continues it). The fault list
    is a function of (binary, frames, seed, strata), whatever ``workers`` or ``executor``.
    ``tmr_ranking``: the ``tmr`` mitigation's layer ranking, a campaign database of the same
    binary or ``"criticality"`` (default: OUT_DIR/inject.db; docs/mitigations.md)."""
    from lsc.inject import campaign, report
    from lsc.inject.faults import parse_fault_model, parse_strata
    from lsc.inject.outcome import Thresholds

    if n is not None and margin is not None:
        raise LscInputError("give -n or --margin, not both")
    if executor == "ray":
        campaign.require_ray()
        campaign.check_address(address)
    mit: tuple[str, ...] = ()
    if mitigations:
        from lsc.inject import mitigations as mitigation_lib

        mit = mitigation_lib.parse(mitigations)
    config = campaign.Config(
        frames=frames, seed=seed, strata=parse_strata(strata),
        fault_model=parse_fault_model(fault_model),
        storages=tuple(s.strip() for s in storages.split(",") if s.strip()) if storages else (),
        n=n, margin=campaign.DEFAULT_MARGIN if margin is None else margin,
        confidence=confidence, thresholds=Thresholds(box_iou, mask_tol, conf, due_cycles),
        snapshots=snapshots, mitigations=mit)
    if tmr_ranking is not None:
        config = campaign.resolve_tmr_ranking(Path(out_dir), config.checked(), tmr_ranking)
    db_path = Path(db) if db is not None else Path(out_dir) / "inject.db"
    plan = campaign.prepare(Path(out_dir), db_path, config, resume)
    (log or _quiet)(f"lsc: {len(plan.todo)} of {len(plan.faults)} faults to run in "
                    f"{plan.n_strata} strata → {db_path}")
    campaign.run(plan, workers, executor, address, progress=as_progress(progress))
    return Campaign(db_path, report.summarize(db_path))


def inject_report(db: str | Path, *, criticality: str | Path | None = None,
                  plot: str | Path | None = None) -> Campaign:
    """``lsc inject report``: the outcome tables of a campaign database with intervals;
    ``criticality``: the campaign's OUT_DIR, to rank the measured per-layer critical-SDC
    exposure against ``lsc criticality`` (Spearman's rho); ``plot``: draw the storage × bit
    heat map and per-layer bars into that folder (the ``eval`` extra)."""
    from lsc.analysis.report import check_outputs
    from lsc.inject import campaign, report
    from lsc.ir.extras import require

    if plot is not None:
        require("eval", "matplotlib", "--plot")
        check_outputs(None, Path(plot))
    db_path = Path(db)
    summary = report.summarize(db_path)
    if criticality is not None:
        if campaign.sha256_of(Path(criticality)) != summary["sha256"]:
            raise LscInputError(f"{criticality} holds another binary than the campaign's "
                                "(sha256 differs)")
        from lsc.inject.mitigations import criticality_ranking

        summary["criticality"] = report.agreement(summary, criticality_ranking(Path(criticality)))
    plots: tuple[Path, ...] = ()
    if plot is not None:
        plots = tuple(report.plot(summary, Path(plot)))
        summary["plots"] = [str(p) for p in plots]
    return Campaign(db_path, summary, plots)


# ---------------------------------------------------------------- listings, data, JSON


def backend_names() -> list[str]:
    """Names of the installed backends (entry points ``lsc.backends``), sorted."""
    from lsc.backends import registry

    return registry.names()


def backends() -> list[dict[str, Any]]:
    """Every installed backend: name, artifact, stage, reference, targets, options."""
    from lsc.compiler.listing import backends_json

    return backends_json()


def targets() -> list[dict[str, Any]]:
    """Every installed backend's targets with their summary figures."""
    from lsc.compiler.listing import targets_json

    return targets_json()


def format_backends() -> str:
    from lsc.compiler.listing import format_backends as fmt

    return fmt()


def format_targets() -> str:
    from lsc.compiler.listing import format_targets as fmt

    return fmt()


def write_lunar_dataset(out_dir: str | Path, splits: Mapping[str, int],
                        size: str | tuple[int, int] = (640, 640), seed: int = 0,
                        formats: str | Sequence[str] = ("yolo", "coco"), overwrite: bool = False,
                        log: Log | None = None) -> dict[str, Any]:
    """``lsc data lunar``: a synthetic lunar rock/crater dataset (YOLO-seg and COCO formats;
    COCO needs pycocotools, the ``eval`` extra); returns the manifest."""
    from lsc.compiler.importer import parse_hw
    from lsc.data.lunar import write_dataset

    hw = parse_hw(size) if isinstance(size, str) else (int(size[0]), int(size[1]))
    fmts = formats.split(",") if isinstance(formats, str) else list(formats)
    return write_dataset(Path(out_dir), dict(splits), size=hw, seed=seed,
                         formats=tuple(f.strip() for f in fmts if f.strip()),
                         overwrite=overwrite, log=log or _quiet)


def to_json(obj: Any) -> str:
    """The JSON text every ``--json`` prints (indented, NaN refused, numpy → Python)."""
    from lsc.compiler.report import dumps

    return dumps(obj)


# ---------------------------------------------------------------- post-processing


def yoloseg_postprocessor(outputs: Mapping[str, "np.ndarray"], input_hw: tuple[int, int],
                          conf_thres: float = 0.25, iou_thres: float = 0.7, max_det: int = 100,
                          output_names: tuple[str, str] = ("output0", "output1")
                          ) -> "YoloSegPostprocessor":
    """The YOLOv8-seg post-processor (``lsc.tasks.yoloseg.YoloSegPostprocessor``: decode,
    exact class-aware NMS, native-resolution masks) sized for a model's raw ``outputs``
    (``output0`` (1, 4+nc+nm, A), ``output1`` (1, nm, ph, pw)). Call it as
    ``post(outputs["output0"], outputs["output1"]) -> Detections`` (boxes x1y1x2y2 in
    input pixels, scores, classes, masks (n, H, W)); it reuses its buffers across frames
    (``Detections.copy()`` keeps one)."""
    from lsc.tasks.yoloseg import YoloSegPostprocessor

    missing = [n for n in output_names if n not in outputs]
    if missing:
        raise LscInputError(f"no output {missing[0]!r} among {', '.join(outputs)}: not a "
                            f"YOLOv8-seg head (name the outputs with output_names=)")
    return YoloSegPostprocessor.for_outputs(
        outputs[output_names[0]].shape, outputs[output_names[1]].shape, input_hw,
        max_det=max_det, conf_thres=conf_thres, iou_thres=iou_thres)


def scene(seed: int = 0, size: tuple[int, int] = (640, 640)) -> "Scene":
    """A built-in synthetic lunar scene (``lsc.data.lunar``, the calibration and test
    data): ``.image`` (H, W, 3) uint8 and its instance labels (``.masks``, ``.classes``,
    ``.boxes``)."""
    from lsc.data.lunar import generate_scene

    return generate_scene(seed, size)


def image_feed(runner: "Runner", image: "np.ndarray") -> dict[str, "np.ndarray"]:
    """{input name: 1x3xHxW float32 in [0, 1]} of an (H, W, 3) uint8 image already at the
    network's input size, as ``lsc eval`` feeds its test images."""
    from lsc.compiler.evaluate import _feed

    if len(runner.inputs) != 1:
        raise LscInputError(f"image_feed needs a single-input model, this one has "
                            f"{len(runner.inputs)} inputs")
    spec = runner.inputs[0]
    if getattr(image, "ndim", 0) != 3 or image.shape[2] != 3:
        raise LscInputError(f"image_feed needs an (H, W, 3) image, got shape "
                            f"{getattr(image, 'shape', None)}")
    if tuple(spec.shape[2:]) != tuple(image.shape[:2]):
        raise LscInputError(f"image {image.shape[0]}x{image.shape[1]} does not match input "
                            f"{spec.name!r} of shape {list(spec.shape)}")
    return _feed(spec.name, image)


__all__ = [
    "Campaign", "CompileResult", "Criticality", "Detections", "Device", "DiffReport", "Fallback",
    "Inspection", "LayerTable", "LscError", "LscInputError", "LscInternalError",
    "PartitionResult", "PredictResult", "Profile", "Progress", "RunResult", "Runner", "Scene", "TensorSpec", "YoloSegPostprocessor",
    "backend_names", "backends", "compile", "criticality", "diff", "evaluate", "format_backends",
    "format_eval", "format_targets", "image_feed", "inject", "inject_report", "inspect", "layers", "load", "predict", "profile", "read", "run", "scene",
    "targets", "to_json", "write_lunar_dataset", "yoloseg_postprocessor",
]
