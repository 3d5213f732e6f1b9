"""Compile options: one frozen record of every flag, validated before any work starts."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lsc.errors import LscInputError

CALIB_METHODS = ("avis", "random", "kcenter")
DEFAULT_PREPROCESS = "yolo"
#: ``lsc compile`` reconstructs the weight rounding unless ``--no-reconstruct``: chosen on the
#: lunar val split (docs/calibration.md, "Choosing the default on val")
DEFAULT_RECONSTRUCT = True


@dataclass(frozen=True)
class CompileOptions:
    model: Path
    out_dir: Path | None = None
    backend: str = "dpu"             # the registered backend to compile for (`lsc backends`)
    target: str | None = None        # None: the backend's default target
    backend_options: tuple[tuple[str, str], ...] = ()   # --backend-option KEY=VALUE, in order
    pass_options: tuple[tuple[str, str], ...] = ()      # --pass-option KEY=VALUE, in order
    input_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    calib: Path | None = None
    calib_method: str | None = None  # None: the documented default
    calib_pool: int | None = None
    calib_size: int | None = None
    seed: int = 0
    bias_correction: bool = True
    equalization: str = "auto"  # auto | on | off
    # Convention for --calib image folders. None: the default ("yolo"; __post_init__ fills
    # it in). Any other value is an explicit choice that needs --calib (validate).
    preprocess: str | None = None
    passes: tuple[str, ...] | None = None
    skip_passes: tuple[str, ...] = ()
    legalize: bool = True
    silu_compensation: bool = True
    silu_reconstruct: str = "auto"   # --silu-reconstruct: auto | on | off (silu-to-hardswish)
    dump_after: Path | None = None
    fidelity_samples: int = 8
    sensitivity: bool = False        # --sensitivity: per-layer analysis (lsc.calib.sensitivity)
    reconstruct: bool = DEFAULT_RECONSTRUCT   # --no-reconstruct: nearest rounding (lsc.calib.reconstruct)
    reconstruct_iters: int | None = None  # --reconstruct-iters; None: the default (__post_init__)
    refine_positions: bool = False   # --refine-positions: output-aware fix positions
    exit_positions: bool = True      # --no-exit-positions: DPU exits on their own rounding
    debug: bool = False

    preprocess_given: bool = field(default=False, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        given = self.preprocess is not None
        object.__setattr__(self, "preprocess_given", given)
        if self.preprocess is None:
            object.__setattr__(self, "preprocess", DEFAULT_PREPROCESS)
        if self.reconstruct_iters is None:
            from lsc.calib.reconstruct import DEFAULT_ITERS
            object.__setattr__(self, "reconstruct_iters", DEFAULT_ITERS)

    def resolved_out_dir(self) -> Path:
        if self.out_dir is not None:
            return Path(self.out_dir)
        return self.model.with_name(self.model.stem + ".lsc")

    def validate(self) -> None:
        if self.calib_method is not None and self.calib_method not in CALIB_METHODS:
            raise LscInputError(f"--calib-method {self.calib_method!r}: choose one of "
                                f"{', '.join(CALIB_METHODS)}")
        for flag, value in (("--calib-pool", self.calib_pool), ("--calib-size", self.calib_size)):
            if value is not None and value <= 0:
                raise LscInputError(f"{flag} must be positive, got {value}")
        if (self.calib_pool is not None and self.calib_size is not None
                and self.calib_size > self.calib_pool):
            raise LscInputError(f"--calib-size {self.calib_size} is larger than --calib-pool "
                                f"{self.calib_pool}")
        if self.reconstruct_iters is not None and self.reconstruct_iters <= 0:
            raise LscInputError(f"--reconstruct-iters must be positive, got {self.reconstruct_iters}")
        if self.silu_reconstruct not in ("auto", "on", "off"):
            raise LscInputError(f"--silu-reconstruct {self.silu_reconstruct!r}: choose auto, on or off")
        if self.equalization not in ("auto", "on", "off"):
            raise LscInputError(f"--equalization {self.equalization!r}: choose auto, on or off")
        if self.preprocess_given and self.calib is None:
            raise LscInputError(f"--preprocess {self.preprocess} applies to --calib image folders, "
                                f"and no --calib is given (the built-in synthetic scenes need "
                                f"no preprocessing): add --calib DIR or drop --preprocess")
