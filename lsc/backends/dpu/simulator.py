"""Bit-exact simulator of an lsc xmodel: DPU subgraphs over a flat arena and explicit on-chip
banks, CPU subgraphs in ORT, with the storage-level fault-injection API (docs/simulator.md).

Machine state: the arena, one uint8 array laid out as the memory plan says (INSTR | PARAM |
IO | WORK), and the on-chip banks FMAP, WGT, BIAS (three more uint8 arrays, sizes from META).
LOAD copies arena bytes into a bank, compute instructions read and write bank bytes only,
SAVE copies bank bytes back; so a flipped bit anywhere propagates as it would on the DPU.
Instructions run in program order, each exactly as docs/isa.md defines (arithmetic in
``kernels``): every operand is read before the result is written. Deterministic: no
randomness, no threading in the integer path.

Host side of a DPU subgraph (what a DPU runner's caller does): each entry's float input is
quantized like ONNX QuantizeLinear (x · 2^pos, round half to even, saturate to int8) into
the entry tensor's arena slot; after the subgraph, each exit's int8 tensor is read back and
dequantized (int8 · 2^-pos, float32).

Fault injection (the stable API; docs/simulator.md): ``Storage`` names every storage element
a fault can hit, ``storage_sizes`` their byte counts, ``BitFlip(storage, byte, bit, step)``
flips one bit just before instruction ``step``; ``execute`` applies a schedule of them, takes
``MachineState`` snapshots at chosen steps and resumes from one. An instruction whose bytes
changed is decoded and checked again before it runs; one that does not decode, fails its
operand checks or runs past its subgraph's END raises ``DpuTrap`` (a detected error).

Hook (kept for existing callers): ``hook(step, instr, arena)`` is called before every
instruction; it may modify ``arena`` in place, so every instruction is then re-decoded from
the arena's INSTR region and re-checked before it runs.

One run at a time per ``Simulator``: the machine's buffers are allocated once and reused.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import numpy as np
import onnx

from lsc.backends.dpu import container, hazards, isa, kernels
from lsc.errors import LscInputError
from lsc.ir.ort import make_session

Hook = Callable[[int, isa.Instr, np.ndarray], None]


class Storage(enum.Enum):
    """Every storage element a fault can hit (docs/simulator.md, "Storages")."""

    INSTR = "INSTR"     # arena region: the instruction stream, fetched from DDR
    PARAM = "PARAM"     # arena region: weights, biases and constants
    IO = "IO"           # arena region: entry / exit buffers the host writes and reads
    WORK = "WORK"       # arena region: intermediate feature maps
    FMAP = "FMAP"       # on-chip feature-map bank
    WGT = "WGT"         # on-chip weight bank
    BIAS = "BIAS"       # on-chip bias bank
    IREG = "IREG"       # the fetched instruction in flight (32 bytes, before decode)


ARENA_STORAGES = (Storage.INSTR, Storage.PARAM, Storage.IO, Storage.WORK)
BANK_STORAGES = (Storage.FMAP, Storage.WGT, Storage.BIAS)      # index = LOAD/SAVE ``bank`` field


@dataclass(frozen=True)
class BitFlip:
    """Flip bit ``bit`` (0 = least significant) of byte ``byte`` of ``storage`` just before
    instruction ``step`` (its global index) is fetched; for IREG, after instruction ``step``
    is fetched and before it is decoded (that execution only)."""

    storage: Storage
    byte: int
    bit: int
    step: int


class DpuTrap(LscInputError):
    """The DPU stopped on a detected error: an instruction that does not decode (unknown
    opcode, a reserved bit set), fails its operand checks, or a subgraph that runs past its
    END. A fault-injection campaign classifies it as a DUE."""

    def __init__(self, step: int, reason: str):
        super().__init__(f"DPU trap at step {step}: {reason}")
        self.step = step
        self.reason = reason


def _frozen(a: np.ndarray) -> np.ndarray:
    c = np.array(a, copy=True)
    c.setflags(write=False)
    return c


@dataclass(frozen=True)
class MachineState:
    """The whole machine right before instruction ``step`` (of DPU subgraph ``subgraph``) runs:
    read-only copies of the arena and the three banks, and what the host holds (graph
    inputs and every value a subgraph produced so far). ``executed`` = instructions run
    before it. Made by ``Simulator.execute(snapshot_at=...)``; resumed by ``execute(start=)``."""

    step: int
    subgraph: int
    executed: int
    arena: np.ndarray
    fmap: np.ndarray
    wgt: np.ndarray
    bias: np.ndarray
    host: tuple[tuple[str, np.ndarray], ...] = field(repr=False)


@dataclass(frozen=True)
class RunResult:
    """``outputs``: every graph output; ``steps``: instructions executed by this call (END
    included); ``snapshots``: step → the state taken there."""

    outputs: dict[str, np.ndarray]
    steps: int
    snapshots: dict[int, MachineState]
    state: MachineState | None = None       # the state at ``stop_at`` (outputs then empty)
    stopped: int | None = None              # the step a ``checks`` callable stopped the run at


def storage_sizes(xm: container.XModel) -> dict[Storage, int]:
    """Bytes per storage: arena regions from the memory plan, banks from META, IREG one
    instruction."""
    sizes = {s: xm.region(s.value)[1] for s in ARENA_STORAGES}
    sizes.update(zip(BANK_STORAGES, container.banks_of(xm.meta)))
    sizes[Storage.IREG] = isa.INSTR_BYTES
    return sizes


def _strided(buf: np.ndarray, addr: int, count: int, length: int, stride: int) -> np.ndarray:
    if count == 1:
        return buf[addr:addr + length].reshape(1, length)
    return np.lib.stride_tricks.as_strided(buf[addr:], shape=(count, length), strides=(stride, 1))


def _reshaped(v: np.ndarray, exit_: dict) -> np.ndarray:
    shape = exit_["shape"]
    if not isinstance(shape, list) or not all(isinstance(d, int) and d > 0 for d in shape) \
            or int(np.prod(shape)) != v.size:
        raise LscInputError(f"exit {exit_['name']!r}: shape {shape!r} does not hold its {v.size} values")
    return v.reshape(shape)


# ------------------------------------------------------------------------- instruction semantics

def _i8(buf: np.ndarray, addr: int, shape: tuple[int, ...]) -> np.ndarray:
    n = int(np.prod(shape))
    return buf[addr:addr + n].view(np.int8).reshape(shape)


def _pads(f: dict) -> tuple[int, int, int, int]:
    return f["pad_t"], f["pad_b"], f["pad_l"], f["pad_r"]


def _move(f, op, arena, fmap, wgt, bias, ws):
    buf = (fmap, wgt, bias)[f["bank"]]
    if f["count"] == 1:                          # one run of bytes: a memoryview copy (memcpy)
        ddr = memoryview(arena)[f["ddr_addr"]:f["ddr_addr"] + f["length"]]
        bank = memoryview(buf)[f["bank_addr"]:f["bank_addr"] + f["length"]]
        src, dst = (ddr, bank) if op == "LOAD" else (bank, ddr)
        return lambda: dst.__setitem__(slice(None), src)
    ddr = _strided(arena, f["ddr_addr"], f["count"], f["length"], f["ddr_stride"])
    bank = _strided(buf, f["bank_addr"], f["count"], f["length"], f["bank_stride"])
    src, dst = (ddr, bank) if op == "LOAD" else (bank, ddr)
    return lambda: np.copyto(dst, src)


def _convlike(f, op, arena, fmap, wgt, bias, ws):
    ih, iw, ic, oc, kh, kw = f["in_h"], f["in_w"], f["in_c"], f["out_c"], f["kh"], f["kw"]
    x = _i8(fmap, f["in_addr"], (ih, iw, ic))
    b = bias[f["bias_addr"]:f["bias_addr"] + 4 * oc].view("<i4")
    out = _i8(fmap, f["out_addr"], (f["out_h"], f["out_w"], oc))
    req = (f["shift_bias"], f["shift_cut"], f["act"], f["act_pos"], f["rnd"])
    sh, sw, pads = f["stride_h"], f["stride_w"], _pads(f)
    if op == "DWCONV":
        w = _i8(wgt, f["wgt_addr"], (oc, kh, kw))
        return lambda: kernels.dwconv(x, w, b, kh, kw, sh, sw, pads, *req, out=out)
    w = _i8(wgt, f["wgt_addr"], (oc, kh, kw, ic))
    if op == "CONV":
        plan = kernels.ConvPlan(x, w, b, kh, kw, sh, sw, pads, *req, ws)
        return lambda: plan(out)
    return lambda: kernels.deconv(x, w, b, kh, kw, *req, out=out, ws=ws)


def _pool(f, op, arena, fmap, wgt, bias, ws):
    x = _i8(fmap, f["in_addr"], (f["in_h"], f["in_w"], f["c"]))
    out = _i8(fmap, f["out_addr"], (f["out_h"], f["out_w"], f["c"]))
    args = (f["mode"], f["kh"], f["kw"], f["stride_h"], f["stride_w"], _pads(f), f["mult"], f["shift"], f["rnd"])
    return lambda: kernels.pool(x, *args, out=out)


def _elew(f, op, arena, fmap, wgt, bias, ws):
    n, c, bc = f["n"], f["c"], f["bcast"]
    a = _i8(fmap, f["a_addr"], (n,))
    b = _i8(fmap, f["b_addr"], (c if bc else n,))
    out = _i8(fmap, f["out_addr"], (n,))
    args = (f["kind"], f["shift_a"], f["shift_b"], f["shift_out"], f["act"], f["rnd"], c if bc else 0)
    return lambda: kernels.elew(a, b, *args, out=out)


def _act(f, op, arena, fmap, wgt, bias, ws):
    a = _i8(fmap, f["in_addr"], (f["n"],))
    out = _i8(fmap, f["out_addr"], (f["n"],))
    args = (f["shift_in"], f["shift_cut"], f["act"], f["act_pos"], f["rnd"])
    return lambda: kernels.act(a, *args, out=out)


def _upsample(f, op, arena, fmap, wgt, bias, ws):
    ih, iw, c, fh, fw = f["in_h"], f["in_w"], f["c"], f["fh"], f["fw"]
    x = _i8(fmap, f["in_addr"], (ih, iw, c))
    out = _i8(fmap, f["out_addr"], (ih * fh, iw * fw, c))
    return lambda: kernels.upsample(x, fh, fw, out=out)


#: opcode → builder of a no-argument callable that executes the instruction on the given
#: buffers (views bound once; the bytes are read when it runs).
_SEMANTICS = {"LOAD": _move, "SAVE": _move, "CONV": _convlike, "DWCONV": _convlike, "DECONV": _convlike,
              "POOL": _pool, "ELEW": _elew, "ACT": _act, "UPSAMPLE": _upsample,
              "END": lambda f, op, *bufs: (lambda: None)}


def bind(ins: isa.Instr, arena: np.ndarray, fmap: np.ndarray, wgt: np.ndarray, bias: np.ndarray,
         ws: kernels.Scratch | None = None) -> Callable[[], None]:
    """A callable executing ``ins`` (already checked) on these buffers (``ws``: scratch memory
    for the kernels' temporaries)."""
    return _SEMANTICS[ins.op](ins.f, ins.op, arena, fmap, wgt, bias, ws)


# ------------------------------------------------------------------------- the simulator

class Simulator:
    """``gemm``: the convolution GEMM engine (``kernels.GEMM_ENGINES``: "ort", ONNX Runtime's
    exact integer GEMM, or "numpy", exact float BLAS); both give identical outputs."""

    def __init__(self, xm: container.XModel, gemm: str = "ort"):
        self.xm = xm
        self.banks = container.banks_of(xm.meta)
        self.dw_bank = container.dw_bank_of(xm.meta)
        self.readable, self.writable = container.access_ranges(xm)
        self.arena_size = xm.memplan["arena_size"]
        self.tensors = {t["name"]: t for t in xm.memplan["tensors"]}
        self.sizes = storage_sizes(xm)
        self.regions = {s: xm.region(s.value) for s in ARENA_STORAGES}
        self._sessions: dict[int, object] = {}
        self._template = np.zeros(self.arena_size, dtype=np.uint8)
        self._i0 = self.regions[Storage.INSTR][0]
        self._template[self._i0:self._i0 + len(xm.instr_bytes)] = np.frombuffer(xm.instr_bytes, np.uint8)
        po, _ = self.regions[Storage.PARAM]
        self._template[po:po + len(xm.params)] = np.frombuffer(xm.params, np.uint8)
        self.last_layer: dict[int, list[str]] = {}
        self.early: dict[int, list[str]] = {}      # layers without instructions (concat by addressing)
        self.subgraph_of: dict[int, int] = {}      # instruction index → its DPU subgraph
        for k, sg in enumerate(xm.subgraphs):
            if sg["device"] != "DPU":
                continue
            for step in range(sg["instr_start"], sg["instr_start"] + sg["instr_count"]):
                self.subgraph_of[step] = k
            for la in sg.get("layers", []):
                done = la["first_instr"] + la["n_instr"] - 1
                if done < sg["instr_start"]:
                    self.early.setdefault(k, []).append(la["output"])
                else:
                    self.last_layer.setdefault(done, []).append(la["output"])
        # the machine: buffers allocated once, every instruction bound to them once
        self.arena = self._template.copy()
        self.bank_arrays = tuple(np.zeros(n, np.uint8) for n in self.banks)
        self.scratch = kernels.Scratch(gemm)
        self._ops = [bind(ins, self.arena, *self.bank_arrays, self.scratch) for ins in xm.instrs]
        self.static_dirty = False      # INSTR / PARAM may differ from the template (``execute`` ran)
        self._dataflow: object = None

    def dataflow(self):
        """The program's ``lsc.backends.dpu.dataflow.Dataflow`` (built once), or None where
        it has none (a unit reads bank bytes it did not write)."""
        if self._dataflow is None:
            from lsc.backends.dpu.dataflow import Dataflow

            self._dataflow = Dataflow.build(self) or False
        return self._dataflow or None

    # ---------------------------------------------------------------- tensor views
    def view(self, arena: np.ndarray, name: str) -> np.ndarray:
        t = self.tensors[name]
        h, w, c = t["shape_hwc"]
        return _strided(arena, t["offset"], h * w, c, t["pixel_stride"]).view(np.int8).reshape(h, w, c)

    def session(self, k: int, sg: dict):
        if k not in self._sessions:
            raw = container.cpu_model_bytes(self.xm, sg)
            try:
                model = onnx.load_from_string(raw)
                self._sessions[k] = make_session(model)
            except Exception as exc:                     # noqa: BLE001 - any ORT/ONNX load failure
                raise LscInputError(f"CPU subgraph {k} cannot be loaded: {str(exc).splitlines()[0][:120]}") from exc
        return self._sessions[k]

    # ---------------------------------------------------------------- faults and states
    def check_flip(self, f: BitFlip) -> None:
        """LscInputError unless ``f`` addresses an existing bit at an existing step."""
        if not isinstance(f, BitFlip) or not isinstance(f.storage, Storage):
            raise LscInputError(f"fault {f!r:.80} is not a BitFlip of a Storage")
        size = self.sizes[f.storage]
        for what, v, hi in (("byte", f.byte, size), ("bit", f.bit, 8), ("step", f.step, len(self.xm.instrs))):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 0 <= v < hi:
                raise LscInputError(f"fault {f.storage.value}: {what} {v!r} outside [0, {hi})")

    def storage_bytes(self, state: MachineState, s: Storage) -> np.ndarray:
        """The bytes of storage ``s`` in ``state`` (read-only); IREG: the instruction that
        would be fetched next."""
        if s in ARENA_STORAGES:
            o, n = self.regions[s]
            return state.arena[o:o + n]
        if s is Storage.IREG:
            o = self._i0 + state.step * isa.INSTR_BYTES
            return state.arena[o:o + isa.INSTR_BYTES]
        return (state.fmap, state.wgt, state.bias)[BANK_STORAGES.index(s)]

    def _flip(self, f: BitFlip, dirty: set[int]) -> None:
        if f.storage in ARENA_STORAGES:
            self.arena[self.regions[f.storage][0] + f.byte] ^= np.uint8(1 << f.bit)
            if f.storage is Storage.INSTR:
                dirty.add(f.byte // isa.INSTR_BYTES)
        else:
            self.bank_arrays[BANK_STORAGES.index(f.storage)][f.byte] ^= np.uint8(1 << f.bit)

    def _state(self, step: int, k: int, executed: int, env: dict) -> MachineState:
        return MachineState(step, k, executed, _frozen(self.arena), *(_frozen(b) for b in self.bank_arrays),
                            tuple((n, _frozen(v)) for n, v in env.items()))

    def _restore(self, st: MachineState) -> tuple[dict, set[int]]:
        if not isinstance(st, MachineState) or st.arena.shape != self.arena.shape or \
                tuple(b.shape[0] for b in (st.fmap, st.wgt, st.bias)) != self.banks or \
                self.subgraph_of.get(st.step) != st.subgraph:
            raise LscInputError("start state does not belong to this model's machine")
        np.copyto(self.arena, st.arena)
        for dst, src in zip(self.bank_arrays, (st.fmap, st.wgt, st.bias)):
            np.copyto(dst, src)
        n = len(self.xm.instr_bytes)
        diff = np.flatnonzero(self.arena[self._i0:self._i0 + n] != self._template[self._i0:self._i0 + n])
        return {k: np.array(v) for k, v in st.host}, set((diff // isa.INSTR_BYTES).tolist())

    # ---------------------------------------------------------------- run
    def run(self, feeds: dict[str, np.ndarray], hook: Hook | None = None,
            capture: dict[str, np.ndarray] | None = None, faults: Iterable[BitFlip] = ()) -> dict[str, np.ndarray]:
        """Run the whole model; returns every graph output. ``capture`` (a dict) receives the
        int8 HWC value of every DPU tensor right after it is complete."""
        return self.execute(feeds, faults=faults, hook=hook, capture=capture).outputs

    def resume(self, state: MachineState, faults: Iterable[BitFlip] = ()) -> RunResult:
        """Continue from a snapshot to the end (``execute(start=state)``)."""
        return self.execute(start=state, faults=faults)

    def execute(self, feeds: dict[str, np.ndarray] | None = None, *, start: MachineState | None = None,
                faults: Iterable[BitFlip] = (), snapshot_at: Iterable[int] = (), hook: Hook | None = None,
                capture: dict[str, np.ndarray] | None = None, stop_at: int | None = None,
                checks: Mapping[int, Callable[[dict], bool]] | None = None) -> RunResult:
        """Run from ``feeds`` (a fresh machine) or from ``start`` (a snapshot) to the end.

        ``faults``: BitFlips, each applied just before its step (steps before ``start.step``
        are rejected, as are addresses outside the storage). ``snapshot_at``: steps at which
        to take a ``MachineState`` (before that step's faults). ``stop_at``: stop right before
        that step (before its faults, which must not be later) and return the state there in
        ``RunResult.state`` (outputs empty). ``checks``: step → callable of the host values,
        called before that step (before its faults) while the machine buffers hold the state
        there; True stops the run (``RunResult.stopped``, outputs empty). Raises DpuTrap on
        a detected error."""
        faults = tuple(faults)
        for f in faults:
            self.check_flip(f)
        self.static_dirty = True
        snaps = {int(s) for s in snapshot_at}
        checks = dict(checks or {})
        if any(s not in self.subgraph_of for s in (*snaps, *checks)):
            raise LscInputError(f"snapshot steps must be instruction indices in [0, {len(self.xm.instrs)})")
        if stop_at is not None and (stop_at not in self.subgraph_of or any(f.step >= stop_at for f in faults)
                                    or (start is not None and stop_at < start.step)):
            raise LscInputError(f"stop_at {stop_at!r} is no DPU step at or after the start with no "
                                f"fault at or after it")
        if start is None:
            env, dirty, k0, step0, executed = self._fresh(feeds), set(), 0, None, 0
        else:
            env, dirty = self._restore(start)
            k0, step0, executed = start.subgraph, start.step, start.executed
            if any(f.step < step0 for f in faults):
                raise LscInputError(f"a fault at a step before the start state's step {step0}")
        run = _Run(faults, snaps, dirty, hook, capture, executed)
        run.stop, run.checks = stop_at, checks
        for k in range(k0, len(self.xm.subgraphs)):
            sg = self.xm.subgraphs[k]
            if sg["device"] == "CPU":
                self._cpu(k, sg, env)
                continue
            if step0 is None or k != k0:
                self._enter(k, sg, env, capture)
                first = sg["instr_start"]
            else:
                first = step0
            self._dpu(k, sg, first, env, run)
            if run.state is not None or run.stopped is not None:
                return RunResult({}, run.executed - executed, run.snapshots, run.state, run.stopped)
            self._leave(sg, env)
        outs = {v["name"]: env[v["name"]] for v in self.xm.iomap["outputs"]}
        return RunResult(outs, run.executed - executed, run.snapshots)

    def _fresh(self, feeds: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        if feeds is None:
            raise LscInputError("execute needs feeds or a start state")
        env: dict[str, np.ndarray] = {}
        for v in self.xm.iomap["inputs"]:
            if v["name"] not in feeds:
                raise LscInputError(f"missing input {v['name']!r}")
            arr = np.asarray(feeds[v["name"]])
            if list(arr.shape) != list(v["shape"]):
                raise LscInputError(f"input {v['name']!r} has shape {list(arr.shape)}, expected {v['shape']}")
            env[v["name"]] = arr.astype(np.float32) if arr.dtype == np.float64 else arr
        np.copyto(self.arena, self._template)
        for b in self.bank_arrays:
            b.fill(0)
        return env

    def _cpu(self, k: int, sg: dict, env: dict) -> None:
        sess = self.session(k, sg)
        try:
            outs = sess.run(sg["outputs"], {n: env[n] for n in sg["inputs"]})
        except Exception as exc:                 # noqa: BLE001 - ORT raises many types
            raise LscInputError(f"CPU subgraph {k} failed in ONNX Runtime: "
                                f"{str(exc).splitlines()[0][:120]}") from exc
        env.update(zip(sg["outputs"], outs))

    def _enter(self, k: int, sg: dict, env: dict, capture) -> None:
        for e in sg["entries"]:
            t = self.tensors[e["tensor"]]
            x = np.asarray(env[e["name"]], dtype=np.float32)
            if x.size != int(np.prod(t["shape_hwc"])):
                raise LscInputError(f"DPU subgraph {k}: entry {e['name']!r} has {x.size} values, "
                                    f"tensor {e['tensor']!r} holds {int(np.prod(t['shape_hwc']))}")
            h, w, c = t["shape_hwc"]
            kernels.quantize_entry(x.reshape(c, h, w), t["fix_pos"], self.view(self.arena, e["tensor"]))
            if capture is not None:
                capture[e["tensor"]] = self.view(self.arena, e["tensor"]).copy()
        if capture is not None:
            for name in self.early.get(k, []):
                capture[name] = self.view(self.arena, name).copy()

    def _leave(self, sg: dict, env: dict) -> None:
        for e in sg["exits"]:
            t = self.tensors[e["tensor"]]
            v = self.view(self.arena, e["tensor"]).transpose(2, 0, 1)[None]
            if "shape" in e:                          # [1, C, L] / [1, C] stored as 1 x L / 1 x 1
                v = _reshaped(v, e)
            if e.get("raw"):
                env[e["name"]] = np.array(v, copy=True, order="C")
            else:
                env[e["name"]] = kernels.dequantize_exit(v, t["fix_pos"])

    def _dpu(self, k: int, sg: dict, first: int, env: dict, run: "_Run") -> None:
        end = sg["instr_start"] + sg["instr_count"]
        instrs, ops, capture = self.xm.instrs, self._ops, run.capture
        if not (run.by_step or run.snap_steps or run.hook or run.dirty or capture or run.checks
                or run.stop is not None):
            stop = next(i for i in range(first, end) if instrs[i].op == "END")   # validated: one exists
            for op in ops[first:stop]:                  # nothing to observe or corrupt: just run
                op()
            run.executed += stop + 1 - first
            return
        for step in range(first, end):
            if step in run.snap_steps:
                run.snapshots[step] = self._state(step, k, run.executed, env)
            if step == run.stop:
                run.state = self._state(step, k, run.executed, env)
                return
            if step in run.checks and run.checks[step](env):
                run.stopped = step
                return
            ireg = ()
            for f in run.by_step.get(step, ()):
                if f.storage is Storage.IREG:
                    ireg += (f,)
                else:
                    self._flip(f, run.dirty)
            ins = instrs[step]
            if run.hook is not None:
                run.hook(step, ins, self.arena)
            run.executed += 1
            if run.hook is not None or ireg or step in run.dirty:
                ins = self._fetch(step, ireg)
                if ins.op == "END":
                    return
                bind(ins, self.arena, *self.bank_arrays, self.scratch)()
            else:
                if ins.op == "END":
                    return
                ops[step]()
            if capture is not None and step in self.last_layer:
                for name in self.last_layer[step]:
                    capture[name] = self.view(self.arena, name).copy()
        raise DpuTrap(end - 1, f"subgraph {k} ran past its last instruction without an END")

    def _fetch(self, step: int, ireg: tuple[BitFlip, ...]) -> isa.Instr:
        """Fetch instruction ``step`` from the arena, apply IREG flips, decode and check it."""
        o = self._i0 + step * isa.INSTR_BYTES
        raw = bytearray(self.arena[o:o + isa.INSTR_BYTES].tobytes())
        for f in ireg:
            raw[f.byte] ^= 1 << f.bit
        try:
            ins = isa.decode(bytes(raw), step)
            isa.check(ins, step, self.banks, self.readable, self.writable, self.dw_bank)
            if self._reschedules(ins, self.xm.instrs[step]):
                hazards.check(self.xm.instrs[:step] + [ins] + self.xm.instrs[step + 1:])
        except LscInputError as exc:
            raise DpuTrap(step, str(exc)) from exc
        return ins

    @staticmethod
    def _reschedules(ins: isa.Instr, orig: isa.Instr) -> bool:
        """Whether a changed instruction moves to another engine or changes its dependency
        tokens (then the program's token and hazard check runs again: the engines would
        deadlock or race where it fails)."""
        return isa.ENGINE_OF[ins.op] != isa.ENGINE_OF[orig.op] or any(
            ins.f.get(k) != orig.f.get(k) for k in ("dep_wait", "dep_signal"))

    # ---------------------------------------------------------------- one layer alone
    def run_layer(self, layer: dict, inputs: dict[str, np.ndarray]) -> np.ndarray:
        """One layer alone: write its int8 HWC ``inputs`` into a fresh arena, run its instructions,
        return its output (how ``lsc diff --per-layer`` isolates a layer's own arithmetic)."""
        arena = self._template.copy()
        banks = tuple(np.zeros(n, np.uint8) for n in self.banks)
        for name, val in inputs.items():
            self.view(arena, name)[...] = val
        for step in range(layer["first_instr"], layer["first_instr"] + layer["n_instr"]):
            bind(self.xm.instrs[step], arena, *banks, self.scratch)()
        return self.view(arena, layer["output"]).copy()

    @staticmethod
    def exec_one(ins: isa.Instr, arena: np.ndarray, banks) -> None:
        """Execute one checked instruction on ``arena`` and ``banks`` (FMAP, WGT, BIAS)."""
        bind(ins, arena, *banks)()


class _Run:
    """Per-call bookkeeping of ``Simulator.execute``."""

    def __init__(self, faults, snaps, dirty, hook, capture, executed):
        self.by_step: dict[int, list[BitFlip]] = {}
        for f in faults:
            self.by_step.setdefault(f.step, []).append(f)
        self.snap_steps, self.dirty, self.hook, self.capture = snaps, dirty, hook, capture
        self.executed = executed
        self.snapshots: dict[int, MachineState] = {}
        self.stop: int | None = None
        self.checks: dict[int, Callable[[dict], bool]] = {}
        self.state: MachineState | None = None
        self.stopped: int | None = None
