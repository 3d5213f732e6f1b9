"""The DPU binary as a fault-injection target (``lsc.backends.base.FaultTarget``).

Wraps the bit-exact ``Simulator`` (docs/simulator.md): storages are the simulator's
``Storage`` members, a ``Flip`` is a ``BitFlip``, a ``DpuTrap`` is ``Detected``, states are
``MachineState`` snapshots. Byte offsets are relative to their storage (arena regions start at
their MEMPLAN offset).

Live ranges (``FaultTarget.live``), read from the binary, each a superset of when a flip of
those bytes can reach an output:

- INSTR: instruction ``i``'s 32 bytes are read once, when it is fetched at step ``i``;
  persistent (DDR keeps them across frames).
- PARAM: each parameter array of the memory plan, from the first to the last LOAD that reads
  any of its bytes; persistent. An array no LOAD reads (and the alignment padding) is dead.
- IO / WORK: each root buffer over the memory plan's live range; an IO entry from its
  subgraph's first step (the host wrote it before), an IO exit until its subgraph's END.
- FMAP / WGT / BIAS: per layer, the union of the bank bytes any of its instructions reads or
  writes (``isa.operands``), over the layer's steps: a layer loads what it reads, so its
  bank content is dead before its first and after its last instruction.
- IREG: the 32 fetched bytes of the instruction in flight, at every step.

Host side (``FaultTarget.host_stages`` / ``host_values``): stage 0 "quantize" is the host work
before the first DPU instruction (the graph inputs quantized into their IO entries), then,
after the last DPU subgraph's END, "dequantize" (its exits read back as float32) and one
"cpu:K" per CPU subgraph after it (ONNX Runtime). Host values are the graph inputs and the
values made after the last DPU subgraph; values of CPU subgraphs between DPU subgraphs are
not modelled (none in a binary whose CPU part is its decode tail).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Mapping

import numpy as np
import onnx

from lsc.backends.base import (Detected, FaultLayer, FaultRun, FaultTarget, Flip, HostStage, HostValue,
                               LiveIndex, LiveRange, TensorLoc, TensorSpec)
from lsc.backends.dpu import container, hazards, isa
from lsc.backends.dpu.simulator import (ARENA_STORAGES, BANK_STORAGES, BitFlip, DpuTrap, MachineState,
                                        Simulator, Storage)
from lsc.errors import LscInputError
from lsc.ir.bits import same_bit_maps


def _union(spans: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[list[int]] = []
    for a, b in sorted(spans):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape:
        return False
    if a.size % 8 == 0 and a.flags.c_contiguous and b.flags.c_contiguous:
        return np.array_equal(a.view(np.uint64), b.view(np.uint64))
    return np.array_equal(a, b)


class DpuFaultTarget(FaultTarget):
    """``FaultTarget`` of one xmodel (one run at a time, like its ``Simulator``)."""

    def __init__(self, xm: container.XModel, path: Path | None = None):
        self.path, self.xm = path, xm
        self.sim = Simulator(xm)
        self.storages = {s.value: n for s, n in self.sim.sizes.items()}
        self.n_steps = len(xm.instrs)
        self.inputs = [TensorSpec(v["name"], tuple(int(d) for d in v["shape"]),
                                  np.dtype(onnx.helper.tensor_dtype_to_np_dtype(v["dtype"])))
                       for v in xm.iomap["inputs"]]
        self.output_names = tuple(v["name"] for v in xm.iomap["outputs"])
        self.layers = tuple(FaultLayer(la["name"], la["kind"], la["first_instr"], la["n_instr"],
                                       self.tensor_loc(la["output"]))
                            for sg in xm.subgraphs for la in sg.get("layers", []))
        self.live = tuple(self._live())
        self._index = LiveIndex(self.live)
        self._dpu_k = [k for k, sg in enumerate(xm.subgraphs) if sg["device"] == "DPU"]
        self._tail = [k for k, sg in enumerate(xm.subgraphs) if self._dpu_k and k > self._dpu_k[-1]]
        self.host_stages, self.host_values = self._host_side()
        self._arch = None
        self._spans: dict[int, list] = {}

    @classmethod
    def load(cls, path: Path) -> "DpuFaultTarget":
        from lsc.backends.dpu.backend import load_xmodel

        return cls(load_xmodel(Path(path)), Path(path))

    # ------------------------------------------------------------------ addressing
    def tensor_loc(self, name: str) -> TensorLoc:
        """A memory-plan tensor's bytes: storage-relative offset, ``h·w·c`` data bytes; a view
        (a concat input) is strided: ``stride`` bytes per pixel of ``row`` bytes."""
        t = self.sim.tensors[name]
        h, w, c = t["shape_hwc"]
        base = self.xm.region(t["region"])[0]
        stride = t["pixel_stride"]
        return TensorLoc(name, t["region"], t["offset"] - base, h * w * c,
                         stride=0 if stride == c else stride, row=0 if stride == c else c)

    def _indices(self, loc: TensorLoc) -> np.ndarray | slice:
        if not loc.stride:
            return slice(loc.offset, loc.offset + loc.nbytes)
        pix = np.arange(loc.nbytes // loc.row) * loc.stride
        return (loc.offset + pix[:, None] + np.arange(loc.row)[None, :]).ravel()

    def _storage(self, name: str) -> Storage:
        try:
            return Storage(name)
        except ValueError:
            raise LscInputError(f"unknown storage {name!r} (known: {', '.join(self.storages)})") from None

    def _bitflip(self, f: Flip) -> BitFlip:
        if not isinstance(f, Flip):
            raise LscInputError(f"fault {f!r:.80} is not a Flip")
        return BitFlip(self._storage(f.storage), f.byte, f.bit, f.step)

    # ------------------------------------------------------------------ live ranges
    def _layer_of_step(self) -> list[str | None]:
        out: list[str | None] = [None] * self.n_steps
        for la in self.layers:
            for s in range(la.first_step, la.first_step + la.n_steps):
                out[s] = la.name
        return out

    def _live(self) -> list[LiveRange]:
        owner = self._layer_of_step()
        ranges = [LiveRange("INSTR", i * isa.INSTR_BYTES, isa.INSTR_BYTES, i, i, owner[i], True)
                  for i in range(self.n_steps)]
        ranges += self._param_ranges()
        ranges += self._buffer_ranges()
        ranges += self._bank_ranges()
        ranges += [LiveRange("IREG", 0, isa.INSTR_BYTES, la.first_step, la.first_step + la.n_steps - 1,
                             la.name, False) for la in self.layers if la.n_steps]
        ranges += [LiveRange("IREG", 0, isa.INSTR_BYTES, s, s, None, False)
                   for s in range(self.n_steps) if owner[s] is None]
        return ranges

    def _param_ranges(self) -> list[LiveRange]:
        po, _ = self.xm.region("PARAM")
        reads = [(i, ins.f) for i, ins in enumerate(self.xm.instrs) if ins.op == "LOAD"]
        spans = np.array([(f["ddr_addr"], f["ddr_addr"] + (f["count"] - 1) * f["ddr_stride"] + f["length"], i)
                          for i, f in reads], dtype=np.int64).reshape(-1, 3)
        out = []
        for p in self.xm.memplan["params"]:
            a, b = p["offset"], p["offset"] + p["size"]
            hit = spans[(spans[:, 0] < b) & (spans[:, 1] > a), 2] if len(spans) else spans[:0, 2]
            if len(hit):
                out.append(LiveRange("PARAM", a - po, p["size"], int(hit.min()), int(hit.max()),
                                     p["key"].rsplit(".", 1)[0], True))
        return out

    def _buffer_ranges(self) -> list[LiveRange]:
        bounds = {}
        for sg in self.xm.subgraphs:
            if sg["device"] == "DPU":
                first, last = sg["instr_start"], sg["instr_start"] + sg["instr_count"] - 1
                bounds.update({e["tensor"]: ("in", first, last) for e in sg["entries"]})
                bounds.update({e["tensor"]: ("out", first, last) for e in sg["exits"]})
        producer = {la.output.name: la.name for la in self.layers}
        out = []
        for t in self.xm.memplan["tensors"]:
            if t["name"] != t["root"] or t["live"] is None:
                continue
            h, w, _ = t["shape_hwc"]
            lo, hi = t["live"]
            kind, first, last = bounds.get(t["name"], (None, lo, hi))
            lo, hi = (first, hi) if kind == "in" else (lo, last) if kind == "out" else (lo, hi)
            base = self.xm.region(t["region"])[0]
            out.append(LiveRange(t["region"], t["offset"] - base, h * w * t["pixel_stride"], lo, hi,
                                 producer.get(t["name"]), False))
        return out

    def _bank_ranges(self) -> list[LiveRange]:
        out = []
        for la in self.layers:
            spans: dict[str, list[tuple[int, int]]] = {}
            for ins in self.xm.instrs[la.first_step:la.first_step + la.n_steps]:
                for sp in isa.operands(ins):
                    if sp.space in isa.BANKS:
                        spans.setdefault(sp.space, []).append((sp.addr, sp.end))
            for bank, iv in spans.items():
                out += [LiveRange(bank, a, b - a, la.first_step, la.first_step + la.n_steps - 1, la.name, False)
                        for a, b in _union(iv)]
        return out

    def last_live_step(self, storage: str, byte: int) -> int:
        """The last step at which a flip of this byte can still matter (−1: never live)."""
        return self._index.last_live_step(storage, byte)

    # ------------------------------------------------------------------ host side
    def _host_side(self) -> tuple[tuple[HostStage, ...], tuple[HostValue, ...]]:
        if not self._dpu_k:
            return (), ()
        stages = [HostStage("quantize", "before"), HostStage("dequantize", "after")]
        stages += [HostStage(f"cpu:{k}", "after") for k in self._tail]
        reads = lambda name: tuple(2 + i for i, k in enumerate(self._tail)  # noqa: E731
                                   if name in self.xm.subgraphs[k]["inputs"])
        outs = set(self.output_names)
        made = [(e["name"], 1) for e in self.xm.subgraphs[self._dpu_k[-1]]["exits"]]
        made += [(n, 2 + i) for i, k in enumerate(self._tail) for n in self.xm.subgraphs[k]["outputs"]]
        values = [HostValue(t.name, -1, (0,) + reads(t.name), t.name in outs) for t in self.inputs]
        values += [HostValue(n, w, tuple(r for r in reads(n) if r > w), n in outs) for n, w in made]
        return tuple(stages), tuple(values)

    def accelerator_span(self) -> tuple[int, int] | None:
        if not self._dpu_k:
            return None
        last = self.xm.subgraphs[self._dpu_k[-1]]
        end = next(i for i in range(last["instr_start"], last["instr_start"] + last["instr_count"])
                   if self.xm.instrs[i].op == "END")
        return self.xm.subgraphs[self._dpu_k[0]]["instr_start"], end

    def enter(self, feeds: Mapping[str, np.ndarray], golden: object) -> MachineState | None:
        g = self._state(golden)
        st = self.execute(feeds, stop_at=g.step).state
        later = {v.name for v in self.host_values if v.written < 0 and v.reads != (0,)}
        host = tuple((n, v if n in later else dict(g.host).get(n, v)) for n, v in st.host)
        st = dataclasses.replace(st, host=host)
        return None if self.states_equal(st, g) else st

    def host_tail(self, state: object, edit) -> dict[str, np.ndarray]:
        st = self._state(state)
        span = self.accelerator_span()
        if span is None or st.step != span[1]:
            raise LscInputError(f"host_tail needs the state at the last DPU END step {span and span[1]}")
        env, _ = self.sim._restore(st)
        edit(1, env)
        self.sim._leave(self.xm.subgraphs[self._dpu_k[-1]], env)
        for i, k in enumerate(self._tail):
            edit(2 + i, env)
            self.sim._cpu(k, self.xm.subgraphs[k], env)
        edit(len(self.host_stages), env)
        return {n: env[n] for n in self.output_names}

    # ------------------------------------------------------------------ execution
    def execute(self, feeds: Mapping[str, np.ndarray] | None = None, *, start: object | None = None,
                faults=(), snapshot_at=(), stop_at: int | None = None,
                converge: Mapping[int, object] | None = None) -> FaultRun:
        flips = tuple(self._bitflip(f) for f in faults)
        last = max((f.step for f in flips), default=-1)        # states before it are not yet faulty
        checks = {int(s): self._converged_check(g, flips, int(s)) for s, g in (converge or {}).items()
                  if int(s) > last}
        try:
            res = self.sim.execute(None if feeds is None else dict(feeds), start=start, faults=flips,
                                   snapshot_at=snapshot_at, stop_at=stop_at, checks=checks)
        except DpuTrap as exc:
            raise Detected(exc.step, exc.reason) from exc
        return FaultRun(res.outputs, res.steps, dict(res.snapshots), res.state, res.stopped)

    def trace(self, feeds: Mapping[str, np.ndarray]) -> object | None:
        """The golden run of ``feeds`` unit by unit (``lsc.backends.dpu.dataflow``)."""
        flow = self.sim.dataflow()
        return None if flow is None else flow.record(dict(feeds))

    def run_traced(self, trace: object, faults=()) -> FaultRun | None:
        flow = self.sim.dataflow()
        if flow is None or trace is None:
            return None
        try:
            r = flow.run(trace, tuple(self._bitflip(f) for f in faults))
        except DpuTrap as exc:
            raise Detected(exc.step, exc.reason) from exc
        return None if r is None else FaultRun(r.outputs, r.steps, {}, None, r.converged)

    def _converged_check(self, golden: object, flips: tuple[BitFlip, ...], step: int):
        """A callable for ``Simulator.execute(checks=)``: whether the live machine equals
        ``golden`` on everything that can still matter at ``step``: the host values and the
        IO / WORK / bank bytes of every transient live range holding ``step``. INSTR and PARAM
        are not compared: the program cannot write them (its writable ranges are IO and
        WORK), so they differ only by a flip of ``flips``, and one whose byte is read again
        at or after ``step`` keeps the run from converging."""
        if not isinstance(golden, MachineState) or golden.step != step:
            raise LscInputError(f"converge[{step}] is not this machine's state at step {step}")
        pending = any(f.storage in (Storage.INSTR, Storage.PARAM)
                      and self.last_live_step(f.storage.value, f.byte) >= step for f in flips)
        spans = self._live_spans(step)
        gold = {s: self.sim.storage_bytes(golden, s) for s in {s for s, _, _ in spans}}

        def check(env: dict) -> bool:
            if pending:
                return False
            return (all(_equal(self._buffer(s)[a:b], gold[s][a:b]) for s, a, b in spans)
                    and same_bit_maps(dict(env.items()), dict(golden.host)))
        return check

    def _live_spans(self, step: int) -> list[tuple[Storage, int, int]]:
        """(storage, start, end) of the transient live bytes at ``step``, merged."""
        if step not in self._spans:
            by: dict[Storage, list[tuple[int, int]]] = {}
            for r in self.live:
                if not r.persistent and r.storage != "IREG" and r.first_step <= step <= r.last_step:
                    by.setdefault(Storage(r.storage), []).append((r.offset, r.offset + r.nbytes))
            self._spans[step] = [(s, a, b) for s, iv in by.items() for a, b in _union(iv)]
        return self._spans[step]

    def _buffer(self, s: Storage) -> np.ndarray:
        """The live machine's bytes of storage ``s`` (a writable view)."""
        if s in ARENA_STORAGES:
            o, n = self.sim.regions[s]
            return self.sim.arena[o:o + n]
        return self.sim.bank_arrays[BANK_STORAGES.index(s)]

    def cycles(self, faults=()) -> int:
        """The cycle model's frame length of the program with the INSTR / IREG flips of
        ``faults`` applied to their instructions (a flip that does not decode: the original)."""
        from lsc.backends.dpu import cycle_model
        from lsc.backends.dpu.storage_map import arch_of

        instrs = list(self.xm.instrs)
        raw = {}
        for f in map(self._bitflip, faults):
            if f.storage in (Storage.INSTR, Storage.IREG):
                i = f.byte // isa.INSTR_BYTES if f.storage is Storage.INSTR else f.step
                k = f.byte % isa.INSTR_BYTES
                raw.setdefault(i, bytearray(self.xm.instr_bytes[i * isa.INSTR_BYTES:(i + 1) * isa.INSTR_BYTES]))
                raw[i][k] ^= 1 << f.bit
        for i, b in raw.items():
            try:
                instrs[i] = isa.decode(bytes(b), i)
            except LscInputError:      # undecodable: the simulator traps on it (a DUE);
                continue               # the cycle model keeps the original instruction
        if self._arch is None:
            self._arch, self._graph = arch_of(self.xm), hazards.check(self.xm.instrs)
        # the schedule graph of the binary's tokens (a flip that changes tokens or engines
        # trapped in the simulator already; one that only moves an address is run in order)
        times = cycle_model.simulate(instrs, self._arch, self._arch.bytes_per_cycle, self._graph)
        return int(max(e for _, e in times))

    # ------------------------------------------------------------------ states
    def _state(self, state: object) -> MachineState:
        if not isinstance(state, MachineState):
            raise LscInputError("not a DPU machine state")
        return state

    def read(self, state: object, loc: TensorLoc) -> np.ndarray:
        data = self.sim.storage_bytes(self._state(state), self._storage(loc.storage))
        self._check_loc(loc)
        return np.array(data[self._indices(loc)], copy=True).view(np.int8)

    def _check_loc(self, loc: TensorLoc) -> None:
        span = loc.nbytes if not loc.stride else (loc.nbytes // max(loc.row, 1) - 1) * loc.stride + loc.row
        if loc.offset < 0 or loc.offset + span > self.storages[self._storage(loc.storage).value]:
            raise LscInputError(f"{loc.name}: bytes [{loc.offset}, {loc.offset + span}) outside {loc.storage}")

    def write(self, state: object, loc: TensorLoc, data: np.ndarray) -> MachineState:
        st = self._state(state)
        s = self._storage(loc.storage)
        self._check_loc(loc)
        vals = np.asarray(data).astype(np.int8, copy=False).reshape(-1).view(np.uint8)
        if vals.shape[0] != loc.nbytes:
            raise LscInputError(f"{loc.name}: {vals.shape[0]} bytes for a {loc.nbytes}-byte location")
        if s in ARENA_STORAGES or s is Storage.IREG:
            arena = np.array(st.arena, copy=True)
            o = self.sim.regions[s][0] if s in ARENA_STORAGES else self.sim.regions[Storage.INSTR][0] \
                + st.step * isa.INSTR_BYTES
            arena[o:o + self.storages[s.value]][self._indices(loc)] = vals
            arena.setflags(write=False)
            return dataclasses.replace(st, arena=arena)
        key = ("fmap", "wgt", "bias")[BANK_STORAGES.index(s)]
        bank = np.array(getattr(st, key), copy=True)
        bank[self._indices(loc)] = vals
        bank.setflags(write=False)
        return dataclasses.replace(st, **{key: bank})

    def states_equal(self, a: object, b: object) -> bool:
        a, b = self._state(a), self._state(b)
        return (a.step == b.step and a.subgraph == b.subgraph and _equal(a.arena, b.arena)
                and _equal(a.fmap, b.fmap) and _equal(a.wgt, b.wgt) and _equal(a.bias, b.bias)
                and same_bit_maps(dict(a.host), dict(b.host)))
