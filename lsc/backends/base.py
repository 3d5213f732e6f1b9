"""The Backend interface: what a code generator / runtime plugs into lsc with.

A backend is a class registered under the entry-point group ``lsc.backends``
(``lsc.backends.registry``); nothing outside its own package imports it by name. The
compiler asks it, in this order:

1. ``oracle(target)``: the support oracle the partitioner asks per node (``supports``,
   ``fusion``); ``None`` means the backend runs every node and nothing falls back;
2. ``quant_scheme(target)``: the quantization it needs (``None``: it compiles the float
   model);
3. ``compile(CompileRequest, out_dir) -> Artifact``: write its files into ``out_dir`` (a
   temporary directory the driver renames into place) and return its report section;
4. ``load(path) -> Runner`` and ``Runner.run(feeds) -> outputs``: run what it compiled.

``reference`` names the backend whose artifact this one is compared with (``lsc diff``);
the driver compiles a backend's reference chain beside it (dpu → ort → fp32), so every
OUT_DIR holds what its diff needs. docs/backends.md walks through writing a backend.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping, Protocol, runtime_checkable

import numpy as np
import onnx

from lsc.errors import LscInputError
from lsc.ir.context import GraphContext
from lsc.ir.partition import PartitionResult, Support


class Stage(str, Enum):
    """Which model a backend compiles: the legalized float model or the quantized one."""

    FLOAT = "float"
    QUANTIZED = "quantized"


@runtime_checkable
class SupportOracle(Protocol):
    """Per-node legality for the partitioner (one source: the backend's own rule table)."""

    name: str                              # the target's name (report.json ``partition.target``)
    compute_engines: tuple[str, ...]       # engines that count as compute (decode-tail rule)

    def supports(self, node: onnx.NodeProto, ctx: GraphContext) -> Support:
        """Whether the target runs ``node`` on its own (activations standalone)."""

    def fusion(self, act: onnx.NodeProto, producer: onnx.NodeProto, engine: str,
               ctx: GraphContext) -> Support | None:
        """Whether activation ``act`` fuses into ``producer`` (run by ``engine``); ``None``
        when ``act`` is no activation this target computes (``supports`` says why)."""


@dataclass(frozen=True)
class ActPositionRule:
    """What a backend's activation unit needs of the fix positions around one activation
    (inclusive bounds, ``None``: unbounded): ``out`` bounds the activation's output position;
    ``acc`` the position of the exact value it reads (a conv's accumulator, wpos + ipos);
    ``inp`` its input's position when it runs standalone (not fused into a producer), and
    ``in_shift_max`` the most its output position may exceed that input's. The backend's
    lowering checks the rule and the quantizer satisfies it (``admits``)."""

    out: tuple[int | None, int | None] = (None, None)
    acc: tuple[int | None, int | None] = (None, None)
    inp: tuple[int | None, int | None] = (None, None)
    in_shift_max: int | None = None
    # A product of two tensors (the op type "Mul"): its output shift, the input positions
    # summed minus the output position, stays inside this range.
    product_shift: tuple[int | None, int | None] = (None, None)

    def admits(self, out: int, acc: int | None = None) -> bool:
        def inside(v, lo_hi):
            lo, hi = lo_hi
            return (lo is None or v >= lo) and (hi is None or v <= hi)
        return inside(out, self.out) and (acc is None or inside(acc, self.acc))


#: The ``QuantScheme.act_rules`` key whose rule's ``out`` bounds every quantized tensor's
#: position (a backend's position fields), not only an activation's.
ANY_TENSOR = "*"


@dataclass(frozen=True)
class QuantScheme:
    """The quantization a backend needs. ``finalize(model, partition=None)`` (optional)
    rewrites the quantized model so that ONNX Runtime computes exactly the backend's
    arithmetic — only on the partition's accelerator nodes, which the driver passes — and
    returns the model and entries merged into report.json ``quantization`` (the DPU's:
    ``dpu_exact``, ``fix_pos``). ``act_rules``: ONNX activation op type (``Clip`` is the
    fused Clip(0, 6); ``Mul``: a two-tensor product; ``ANY_TENSOR``: every quantized tensor)
    → the ``ActPositionRule`` the backend needs; the quantizer's positions satisfy every
    rule."""

    name: str
    power_of_two: bool = True
    per_tensor: bool = True
    finalize: Callable[..., tuple[onnx.ModelProto, dict]] | None = None
    act_rules: Mapping[str, ActPositionRule] = field(default_factory=dict)


@dataclass(frozen=True)
class TargetInfo:
    name: str
    description: str
    default: bool = False
    summary: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CompileRequest:
    """What a backend's ``compile`` receives: the model of its stage (quantized when it has a
    quantization scheme, else the legalized float model), the float model, the typed
    partition and the target it was partitioned for."""

    model: onnx.ModelProto
    float_model: onnx.ModelProto
    partition: PartitionResult
    target: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Artifact:
    """What ``compile`` wrote: file names relative to OUT_DIR, report.json's
    ``backends.<name>`` section, and one line for the compile log."""

    backend: str
    files: tuple[str, ...]
    report: Mapping[str, Any]
    summary: str = ""


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: np.dtype


@dataclass(frozen=True)
class StoragePiece:
    """One piece of an accelerator binary's storage and when its content matters (what
    ``lsc criticality`` turns into exposure: bytes × residency).

    ``region`` is the backend's storage name (the DPU's INSTR, PARAM, IO, WORK and on-chip
    FMAP, WGT, BIAS); ``layer`` the lowered layer the bytes belong to (None: shared);
    ``live`` the instruction steps [first, last] over which the value must survive
    (None: persistent, held for the whole frame)."""

    region: str
    name: str
    layer: str | None
    nbytes: int
    live: tuple[int, int] | None


@dataclass(frozen=True)
class StorageLayer:
    """A lowered layer: its name, kind and instruction steps [first_instr, first_instr + n_instr)."""

    name: str
    kind: str
    first_instr: int
    n_instr: int


@dataclass(frozen=True)
class HostBuffer:
    """A host-side buffer the runtime fills or reads per frame (the DPU's quantize /
    dequantize): ``float_bytes`` of the float tensor, ``device_bytes`` of its device copy."""

    name: str
    direction: str                         # "in" (host → device) | "out" (device → host)
    float_bytes: int
    device_bytes: int


@dataclass(frozen=True)
class StorageMap:
    """Everything the criticality analysis needs from a compiled binary: its storage pieces,
    layers, the time each instruction step starts and ends (cycles, from the backend's
    cycle model), the host buffers and what the loader keeps resident besides the pieces."""

    backend: str
    target: str
    clock_mhz: float
    ddr_bytes_per_cycle: float
    pieces: tuple[StoragePiece, ...]
    layers: tuple[StorageLayer, ...]
    step_cycles: tuple[tuple[int, int], ...]   # per instruction step: (start, end) cycle
    host_buffers: tuple[HostBuffer, ...] = ()
    loader_bytes: int = 0

    @property
    def total_cycles(self) -> int:
        return max((e for _, e in self.step_cycles), default=0)


@dataclass(frozen=True)
class Phase:
    """A measured interval of one frame: ``kind`` "host" (CPU work of the runtime) or
    "accelerator" (the device's part, whose own time comes from the cycle model)."""

    kind: str
    seconds: float


@dataclass(frozen=True)
class Constant:
    """A hardware or energy constant with its range and source: ``lo`` == ``hi`` where the
    source gives one value; ``source`` a document (datasheet, product guide, paper) or
    "assumption: <why>". ``lsc profile`` carries the range into its intervals."""

    name: str
    lo: float
    hi: float
    unit: str
    source: str


@dataclass(frozen=True)
class ProgramCost:
    """What one frame of a compiled accelerator program costs by the backend's cycle model
    (``Backend.cost``): cycles on the critical path and per engine (busy cycles), MACs, the
    bytes moved to and from DDR, the clock it was costed at, and the target's energy
    constants (``energy``: name → Constant; empty when the target states none)."""

    backend: str
    target: str
    clock_mhz: float
    total_cycles: int
    engine_busy_cycles: Mapping[str, int]
    macs: int
    ddr_read_bytes: int
    ddr_write_bytes: int
    energy: Mapping[str, Constant] = field(default_factory=dict)

    @property
    def seconds(self) -> float:
        return self.total_cycles / (self.clock_mhz * 1e6)

    @property
    def ddr_bytes(self) -> int:
        return self.ddr_read_bytes + self.ddr_write_bytes


class Runner(ABC):
    """A loaded artifact. ``run(feeds)`` returns every graph output by name."""

    backend: str = ""
    path: Path | None = None

    @property
    @abstractmethod
    def inputs(self) -> list[TensorSpec]: ...

    @property
    @abstractmethod
    def output_names(self) -> list[str]: ...

    @abstractmethod
    def run(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def __call__(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.run(feeds)

    def output_lsb(self) -> dict[str, float]:
        """Output name → its fixed-point step, for outputs that have one (``lsc diff`` LSB)."""
        return {}

    def run_phases(self, feeds: Mapping[str, np.ndarray],
                   on_mark: Callable[[str], None] | None = None
                   ) -> tuple[dict[str, np.ndarray], tuple[Phase, ...]] | None:
        """``run`` with its wall time split into host and accelerator phases, in order
        (``lsc criticality`` measures the host side with it); None: not supported.
        ``on_mark(kind)``, when given, is called at each phase boundary with the kind of the
        phase that starts there ("host", "accelerator"; "end" after the last one)."""
        return None


# ------------------------------------------------------------------ fault injection
# The surface a fault-injection campaign (lsc.inject) drives a compiled artifact through:
# the backend's bit-exact machine, addressed as (storage, byte, bit) at an instruction step.

@dataclass(frozen=True)
class Flip:
    """One bit upset: bit ``bit`` (0 = LSB) of byte ``byte`` of storage ``storage`` (a name in
    ``FaultTarget.storages``), applied just before instruction ``step`` (global index)."""

    storage: str
    byte: int
    bit: int
    step: int


@dataclass(frozen=True)
class TensorLoc:
    """Where a tensor's bytes live in a storage: ``nbytes`` from byte ``offset``; a strided
    tensor (``stride`` > 0, e.g. a concat's input view) holds ``row`` bytes every ``stride``
    bytes from ``offset`` (``nbytes`` counts its data bytes only)."""

    name: str
    storage: str
    offset: int
    nbytes: int
    stride: int = 0
    row: int = 0


@dataclass(frozen=True)
class FaultLayer:
    """A lowered layer: instruction steps [first_step, first_step + n_steps) and its int8
    output tensor."""

    name: str
    kind: str
    first_step: int
    n_steps: int
    output: TensorLoc


@dataclass(frozen=True)
class LiveRange:
    """Bytes [offset, offset + nbytes) of ``storage`` whose content can reach the outputs when
    flipped just before a step in [first_step, last_step] (a superset: a flip outside every
    range of its byte is masked). ``persistent``: the bytes hold their value across frames
    (INSTR, PARAM), so an upset at any time of a frame reaches the next read; first_step is
    the bytes' first read, last_step their last."""

    storage: str
    offset: int
    nbytes: int
    first_step: int
    last_step: int
    layer: str | None
    persistent: bool


class LiveIndex:
    """Per-byte questions over a set of live ranges (the target's and the campaign's)."""

    def __init__(self, ranges):
        by: dict[str, list[LiveRange]] = {}
        for r in ranges:
            by.setdefault(r.storage, []).append(r)
        self._by = {s: (np.array([r.offset for r in rs], np.int64),
                        np.array([r.offset + r.nbytes for r in rs], np.int64),
                        np.array([r.last_step for r in rs], np.int64),
                        np.array([r.first_step if r.persistent else -1 for r in rs], np.int64))
                    for s, rs in by.items()}

    def _hit(self, storage: str, byte: int):
        a, b, last, first = self._by.get(storage, (np.zeros(0, np.int64),) * 4)
        m = (a <= byte) & (b > byte)
        return last[m], first[m]

    def last_live_step(self, storage: str, byte: int) -> int:
        """The last step at which a flip of this byte can still matter (−1: never live)."""
        last, _ = self._hit(storage, byte)
        return int(last.max()) if len(last) else -1

    def first_read(self, storage: str, byte: int) -> int | None:
        """The first read of a persistent byte (None: not persistent or never read)."""
        _, first = self._hit(storage, byte)
        first = first[first >= 0]
        return int(first.min()) if len(first) else None


@dataclass(frozen=True)
class FaultRun:
    """What ``FaultTarget.execute`` returns: every graph output (empty when it stopped early),
    the instructions this call executed, the snapshots taken (step → opaque state), the state
    at ``stop_at`` (None when run to the end) and the step at which it stopped because the
    machine state equalled a ``converge`` state (None otherwise)."""

    outputs: dict[str, np.ndarray]
    steps: int
    snapshots: dict[int, object]
    state: object | None
    converged: int | None = None


class Detected(LscInputError):
    """A detected error (trap, illegal instruction, validator rejection): a campaign's DUE."""

    def __init__(self, step: int, reason: str):
        super().__init__(f"detected error at step {step}: {reason}")
        self.step = step
        self.reason = reason


@dataclass(frozen=True)
class HostStage:
    """One step of the host side of a frame, in frame order: ``phase`` "before" (the host work
    before the accelerator's first instruction) or "after" (after its last END)."""

    name: str
    phase: str


@dataclass(frozen=True)
class HostValue:
    """A tensor the host runtime holds in a frame: a graph input (``written`` −1: handed in by
    the caller before the frame) or a value made after the accelerator (``written``: the
    index of the host stage that makes it); ``reads``: the host stages that read it;
    ``output``: a graph output (read after the last stage by the caller)."""

    name: str
    written: int
    reads: tuple[int, ...]
    output: bool


class FaultTarget(ABC):
    """A compiled artifact's machine for fault injection (``Backend.fault_target``).

    ``storages``: storage name → bytes; ``layers`` in execution order; ``n_steps``
    instructions; ``inputs`` as ``Runner.inputs``; ``live``: the byte × step ranges whose
    upsets can matter (everything else is masked by construction); ``output_names``;
    ``path``: the artifact file (None when not loaded from one).

    Host side (``host_stages``, ``host_values``, ``enter``, ``host_tail``; empty / None when
    the target has none): the host values of a frame and the stages that write and read
    them, so a campaign can flip bits in host memory too (lsc.inject.host)."""

    storages: dict[str, int]
    layers: tuple[FaultLayer, ...]
    n_steps: int
    inputs: list[TensorSpec]
    live: tuple[LiveRange, ...] = ()
    output_names: tuple[str, ...] = ()
    path: Path | None = None
    host_stages: tuple[HostStage, ...] = ()
    host_values: tuple[HostValue, ...] = ()

    def accelerator_span(self) -> tuple[int, int] | None:
        """(first step of the first accelerator subgraph, step of the last one's END), None
        without a host side."""
        return None

    def enter(self, feeds: Mapping[str, np.ndarray], golden: object) -> object | None:
        """The machine state at the accelerator's first step for ``feeds`` (the host's
        "before" stages run on them), with the graph inputs' host copies taken from
        ``golden`` (the fault-free state there) when nothing reads them later; None when it
        equals ``golden`` on every byte and host value."""
        raise LscInputError("this target has no host side")

    def host_tail(self, state: object, edit: Callable[[int, dict], None]) -> dict[str, np.ndarray]:
        """From ``state`` (taken at the last accelerator END step) run the "after" host stages,
        calling ``edit(stage, values)`` on the live host values before each of them and
        ``edit(len(host_stages), values)`` after the last; returns every graph output."""
        raise LscInputError("this target has no host side")

    @abstractmethod
    def execute(self, feeds: Mapping[str, np.ndarray] | None = None, *, start: object | None = None,
                faults=(), snapshot_at=(), stop_at: int | None = None,
                converge: Mapping[int, object] | None = None) -> FaultRun:
        """Run from ``feeds`` (fresh machine) or ``start`` (a state) to the end, or up to (not
        including) step ``stop_at``, returning the state there in ``FaultRun.state``;
        ``converge``: step → a state (of a fault-free run): at such a step after the last
        fault's, the run stops (``FaultRun.converged``) when its machine equals that state on
        every byte still live then (``live``) and on the host values. Raises Detected on a
        detected error."""

    @abstractmethod
    def read(self, state: object, loc: TensorLoc) -> np.ndarray:
        """An int8 copy of ``loc``'s bytes in ``state`` (flat, ``loc.nbytes`` long)."""

    @abstractmethod
    def write(self, state: object, loc: TensorLoc, data: np.ndarray) -> object:
        """A new state equal to ``state`` with ``loc``'s bytes replaced by ``data``."""

    @abstractmethod
    def states_equal(self, a: object, b: object) -> bool:
        """Whether two states are the same whole machine state."""

    def cycles(self, faults=()) -> int | None:
        """Device cycles of one frame with ``faults`` applied to the program (a corrupted
        instruction may run longer); None: this target has no timing model."""
        return None

    def trace(self, feeds: Mapping[str, np.ndarray]) -> object | None:
        """A golden run of ``feeds`` recorded for ``run_traced`` (None: this target has no
        dataflow-aware resumption)."""
        return None

    def run_traced(self, trace: object, faults=()) -> FaultRun | None:
        """``execute(feeds, faults=faults)`` of the frame ``trace`` recorded, executing only
        what the corrupted data reaches (the rest reuses the golden run); stops as converged
        (``FaultRun.converged``) once nothing that can still matter differs. The same outputs
        as ``execute``; None: these faults need ``execute`` (the target cannot track them)."""
        return None


class Backend(ABC):
    """One plug-in. Subclasses set the class attributes and implement compile and load."""

    name: ClassVar[str]
    description: ClassVar[str]
    artifact: ClassVar[str]                 # the file it writes into OUT_DIR
    stage: ClassVar[Stage] = Stage.QUANTIZED
    reference: ClassVar[str | None] = None  # what ``lsc diff`` compares it with
    selectable: ClassVar[bool] = True       # can be ``lsc compile --backend`` (needs an oracle);
                                            # reference backends are compiled beside others
    options: ClassVar[Mapping[str, str]] = {}   # --backend-option keys → what they take

    def targets(self) -> list[TargetInfo]:
        return []

    def default_target(self) -> str | None:
        return next((t.name for t in self.targets() if t.default), None)

    def check_target(self, target: str | None) -> str | None:
        """The target name to use (``None``: the default); LscInputError for an unknown one."""
        known = self.targets()
        if target is None:
            return self.default_target()
        if not known:
            raise LscInputError(f"backend {self.name!r} has no targets (got --target {target})")
        names = {t.name.lower() for t in known}
        if target.lower() not in names:
            raise LscInputError(f"backend {self.name!r} has no target {target!r} "
                                f"(known: {', '.join(t.name for t in known)})")
        return target

    def check_options(self, options: Mapping[str, str]) -> dict[str, Any]:
        """``--backend-option KEY=VALUE`` pairs → the options ``compile`` receives, validated
        before any work starts; LscInputError names a bad one."""
        unknown = [k for k in options if k not in self.options]
        if unknown:
            known = ", ".join(self.options) or "none"
            raise LscInputError(f"backend {self.name!r}: unknown option {unknown[0]!r} "
                                f"(known: {known})")
        return dict(options)

    def oracle(self, target: str | None) -> SupportOracle | None:
        return None

    def quant_scheme(self, target: str | None) -> QuantScheme | None:
        return None

    @abstractmethod
    def compile(self, request: CompileRequest, out_dir: Path) -> Artifact: ...

    @abstractmethod
    def load(self, path: Path) -> Runner: ...

    def claims(self, path: Path) -> bool:
        """Whether a file given to ``lsc run`` / ``lsc inspect`` is this backend's artifact."""
        return path.name == self.artifact

    def inspect(self, path: Path, asm: bool = False) -> tuple[str, dict]:
        """(text, json) describing an artifact for ``lsc inspect``."""
        raise LscInputError(f"backend {self.name!r} has nothing to inspect in {path.name}")

    def storage_map(self, path: Path, section: Mapping[str, Any] | None = None
                    ) -> StorageMap | None:
        """The storage pieces, layers and per-instruction times of the compiled artifact at
        ``path`` (``section``: its report.json ``backends.<name>`` entry, for the settings it
        was costed with); None: this backend has no storage model (``lsc criticality``)."""
        return None

    def cost(self, path: Path, section: Mapping[str, Any] | None = None) -> ProgramCost | None:
        """One frame's cycles, MACs and DDR bytes of the artifact at ``path`` by the backend's
        cycle model, with its target's energy constants (``section`` as for
        ``storage_map``); None: this backend has no cycle model (``lsc profile``)."""
        return None

    def fault_target(self, path: Path) -> FaultTarget:
        """The fault-injection machine of the artifact at ``path`` (``lsc inject``)."""
        raise LscInputError(f"backend {self.name!r} has no fault-injection target")

    def per_layer_diff(self, out_dir: Path, reference: "Backend", feeds: list[dict]
                       ) -> tuple[list[dict], dict | None]:
        """Optional per-tensor comparison for ``lsc diff --per-layer``: (rows, first row that
        differs)."""
        raise LscInputError(f"backend {self.name!r} has no per-layer comparison")


__all__ = ["ActPositionRule", "Artifact", "Backend", "CompileRequest", "Detected", "FaultLayer",
           "FaultRun", "FaultTarget", "Flip", "HostBuffer", "LiveIndex", "LiveRange", "Phase", "TensorLoc",
           "QuantScheme", "Runner", "Stage", "StorageLayer", "StorageMap", "StoragePiece",
           "SupportOracle", "TargetInfo", "TensorSpec"]
__all__ += ["Constant", "ProgramCost"]
