"""Dataflow-aware resumption of a faulty run against a recorded golden run (docs/faults.md,
"Fast campaigns").

The frame, as ``Simulator.execute`` runs it, is cut into **units**: per DPU subgraph its entry
quantization, the instructions of each layer (and each run of instructions no layer owns),
its exit read-back; each CPU subgraph. Every unit has exact read and write sets: arena bytes
(the DDR rows of LOAD and SAVE, the entry and exit tensor views) and host values (names).
The bank bytes are private to a unit: every layer LOADs what it reads (``build`` checks it
byte by byte and returns None otherwise), so a unit's effect is a function of the arena
bytes and host values it reads.

**Atoms** are the common refinement of all those byte intervals: every unit reads or writes
an atom whole or not at all. A faulty run keeps a set of *dirty* atoms and host names (those
that may differ from the golden run) and the invariant that a dirty atom's bytes in the
machine's arena hold the faulty run's values. A unit none of whose inputs is dirty and with
no flip in its steps is skipped: its outputs are the golden ones, so its written atoms
become clean. Any other unit runs on the machine after its clean input bytes are refreshed
from the golden run (the arena holds stale bytes elsewhere); then the atoms of each transfer
it wrote (a SAVE's rows, an entry tensor) are dirty iff that transfer's bytes differ from the
golden ones (masking inside a layer: saturation, ReLU, rounding cleans them). An atom whose next access is a write, or none, is dropped from the
dirty set (no one reads that value). When nothing is dirty and no flip is pending, the run
has re-joined the golden run: it stops, converged. Outputs otherwise come from the host
values, bit for bit those of a full ``Simulator.execute`` with the same flips.

Instruction flips (INSTR, IREG): the corrupted instruction is fetched, decoded and checked as
``Simulator.execute`` does (a trap is the same trap) and its unit always runs; ``run``
returns None (the caller runs the snapshot path) where the corrupted instruction decodes to
other operand spans than the original (it would read or write other bytes than the unit's
sets). The machine's INSTR and PARAM bytes stay the template's between runs (flips are
undone after each).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import numpy as np

from lsc.backends.dpu import isa
from lsc.backends.dpu.simulator import BitFlip, Simulator, Storage, bind
from lsc.errors import LscInputError
from lsc.ir.bits import same_bits

_INSTR_BYTES = isa.INSTR_BYTES

DATA_STORAGES = ("PARAM", "IO", "WORK", "FMAP", "WGT", "BIAS")
CODE_STORAGES = ("INSTR", "IREG")


#: A run of bytes as an instruction addresses it: ``count`` rows of ``length`` bytes,
#: ``stride`` apart, from arena offset ``addr``.
Rows = tuple[int, int, int, int]


@dataclass(frozen=True)
class Spans:
    """Byte runs (``Rows``) of one unit in the IO/WORK arena, each with its atoms in byte
    order and their lengths."""

    rows: tuple[Rows, ...]
    atoms: tuple[np.ndarray, ...]
    lens: tuple[np.ndarray, ...]

    @property
    def all_atoms(self) -> np.ndarray:
        return np.concatenate(self.atoms) if self.atoms else np.zeros(0, np.int64)


@dataclass(frozen=True)
class Unit:
    """One unit of the frame: ``kind`` "enter" | "dpu" | "leave" | "cpu" of subgraph ``k``;
    DPU steps [first, end); the IO/WORK bytes it reads (``reads``) and writes (``writes``);
    ``in_atoms`` every atom it reads (PARAM included); host names in and out; ``kill`` the
    atoms (``host_kill`` the names) no later unit reads before they are written again."""

    kind: str
    k: int
    first: int
    end: int
    reads: Spans
    writes: Spans
    in_atoms: np.ndarray
    w_atoms: np.ndarray
    host_in: tuple[str, ...]
    host_out: tuple[str, ...]
    kill: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    host_kill: tuple[str, ...] = ()


@dataclass(frozen=True)
class Trace:
    """A golden run recorded per unit: the bytes of each unit's read rows at its start
    (``reads[u][j]``, count × length) and of its write rows at its end, every host value,
    the graph outputs."""

    reads: tuple[tuple[np.ndarray, ...], ...]
    writes: tuple[tuple[np.ndarray, ...], ...]
    host: dict
    outputs: dict


@dataclass(frozen=True)
class FlowRun:
    outputs: dict
    steps: int
    converged: int | None


def _view(buf: np.ndarray, r: Rows) -> np.ndarray:
    addr, count, length, stride = r
    return np.lib.stride_tricks.as_strided(buf[addr:], shape=(count, length), strides=(stride, 1))


def _equal(view: np.ndarray, g: np.ndarray) -> bool:
    """Bytes equal: a contiguous run compared as memory (memcmp), a strided one elementwise."""
    if view.shape[0] == 1:
        return memoryview(view) == memoryview(g)
    return bool((view == g).all())


def _intervals(rows) -> list[tuple[int, int]]:
    return [(a + j * st, a + j * st + n) for a, c, n, st in rows for j in range(c)]


def _bytes(iv: list[tuple[int, int]]) -> np.ndarray:
    if not iv:
        return np.zeros(0, np.int64)
    return np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in iv])


def _rows(addr: int, count: int, length: int, stride: int) -> Rows:
    """Rows back to back as one row."""
    if count == 1 or stride == length:
        return (addr, 1, count * length, count * length)
    return (addr, count, length, stride)


def _span_rows(s) -> Rows:
    return _rows(s.addr, s.count, s.length, s.stride)


def _tensor_rows(sim: Simulator, name: str) -> Rows:
    t = sim.tensors[name]
    h, w, c = t["shape_hwc"]
    return _rows(t["offset"], h * w, c, t["pixel_stride"])


def _private_banks(sim: Simulator, instrs) -> bool:
    """Whether every bank byte these instructions read was written by an earlier one of them."""
    written = {b: np.zeros(n, bool) for b, n in zip(isa.BANKS, sim.banks)}
    for ins in instrs:
        spans = isa.operands(ins)
        for s in spans:
            if s.space in written and not s.write and not written[s.space][_bytes(_intervals([_span_rows(s)]))].all():
                return False
        for s in spans:
            if s.space in written and s.write:
                written[s.space][_bytes(_intervals([_span_rows(s)]))] = True
    return True


class Dataflow:
    """The units and atoms of one simulator's program (``build``), and faulty runs on it."""

    def __init__(self, sim: Simulator, raw: list[dict]):
        self.sim = sim
        po, pn = sim.regions[Storage.PARAM]
        self.param = (po, po + pn)
        ends = {x for u in raw for a, b in _intervals((*u["r"], *u["p"], *u["w"])) for x in (a, b)}
        self.breaks = np.array(sorted(ends), np.int64)
        self.units = tuple(self._unit(u) for u in raw)
        self._events()
        self.dirty = np.zeros(max(len(self.breaks) - 1, 0), bool)
        self.step_unit = {s: i for i, u in enumerate(self.units) for s in range(u.first, u.end)}
        # views of the machine's arena (allocated once by the simulator) per unit and row run
        self.rviews = tuple(tuple(_view(sim.arena, r) for r in u.reads.rows) for u in self.units)
        self.wviews = tuple(tuple(_view(sim.arena, r) for r in u.writes.rows) for u in self.units)

    # ---------------------------------------------------------------- construction
    @classmethod
    def build(cls, sim: Simulator) -> "Dataflow | None":
        """The dataflow of ``sim``'s program, or None where a unit reads a bank byte it did
        not write (then a skipped unit could change a later one) or a transfer straddles
        PARAM and the data regions."""
        raw: list[dict] = []
        xm = sim.xm
        po, pn = sim.regions[Storage.PARAM]
        in_param = lambda r: po <= r[0] and r[0] + (r[1] - 1) * r[3] + r[2] <= po + pn  # noqa: E731
        outside = lambda r: r[0] + (r[1] - 1) * r[3] + r[2] <= po or r[0] >= po + pn   # noqa: E731
        for k, sg in enumerate(xm.subgraphs):
            if sg["device"] == "CPU":
                raw.append(dict(kind="cpu", k=k, first=-1, end=-1, r=(), p=(), w=(), hin=tuple(sg["inputs"]),
                                hout=tuple(sg["outputs"])))
                continue
            start, stop = sg["instr_start"], sg["instr_start"] + sg["instr_count"]
            end = next(i for i in range(start, stop) if xm.instrs[i].op == "END") + 1
            raw.append(dict(kind="enter", k=k, first=-1, end=-1, r=(), p=(), hout=(),
                            hin=tuple(e["name"] for e in sg["entries"]),
                            w=tuple(_tensor_rows(sim, e["tensor"]) for e in sg["entries"])))
            for a, b in _cuts(sim, start, end):
                instrs = xm.instrs[a:b]
                if not _private_banks(sim, instrs):
                    return None
                spans = [s for ins in instrs for s in isa.operands(ins) if s.space == "DDR"]
                reads = [_span_rows(s) for s in spans if not s.write]
                writes = tuple(_span_rows(s) for s in spans if s.write)
                if not all(in_param(r) or outside(r) for r in reads) or not all(outside(r) for r in writes):
                    return None
                raw.append(dict(kind="dpu", k=k, first=a, end=b, hin=(), hout=(), w=writes,
                                r=tuple(r for r in reads if outside(r)), p=tuple(r for r in reads if in_param(r))))
            raw.append(dict(kind="leave", k=k, first=-1, end=-1, w=(), p=(), hin=(),
                            r=tuple(_tensor_rows(sim, e["tensor"]) for e in sg["exits"]),
                            hout=tuple(e["name"] for e in sg["exits"])))
        return cls(sim, raw)

    def _atoms(self, iv: list[tuple[int, int]]) -> np.ndarray:
        if not iv:
            return np.zeros(0, np.int64)
        a = np.searchsorted(self.breaks, [x for x, _ in iv])
        b = np.searchsorted(self.breaks, [y for _, y in iv])
        return np.concatenate([np.arange(x, y, dtype=np.int64) for x, y in zip(a, b)])

    def _spans(self, rows) -> Spans:
        lens = np.diff(self.breaks)
        atoms = tuple(self._atoms(_intervals([r])) for r in rows)
        return Spans(tuple(rows), atoms, tuple(lens[a] for a in atoms))

    def _unit(self, u: dict) -> Unit:
        reads, writes = self._spans(u["r"]), self._spans(u["w"])
        p_atoms = self._atoms(_intervals(u["p"]))
        return Unit(u["kind"], u["k"], u["first"], u["end"], reads, writes,
                    np.unique(np.concatenate([reads.all_atoms, p_atoms])), np.unique(writes.all_atoms),
                    u["hin"], u["hout"])

    def _events(self) -> None:
        """Per atom its accesses in unit order (CSR: ``ev_ptr``, ``ev_unit``, ``ev_read``,
        ``ev_write``); each unit's ``kill`` and ``host_kill``."""
        n_atoms = max(len(self.breaks) - 1, 0)
        a_list, u_list, r_list, w_list = [], [], [], []
        for i, u in enumerate(self.units):
            both = np.union1d(u.in_atoms, u.w_atoms)
            a_list.append(both)
            u_list.append(np.full(len(both), i, np.int64))
            r_list.append(np.isin(both, u.in_atoms))
            w_list.append(np.isin(both, u.w_atoms))
        atom = np.concatenate(a_list) if a_list else np.zeros(0, np.int64)
        unit = np.concatenate(u_list) if u_list else atom
        order = np.lexsort((unit, atom))
        atom, unit = atom[order], unit[order]
        self.ev_unit = unit
        self.ev_read = np.concatenate(r_list)[order] if r_list else np.zeros(0, bool)
        self.ev_write = np.concatenate(w_list)[order] if w_list else np.zeros(0, bool)
        self.ev_ptr = np.searchsorted(atom, np.arange(n_atoms + 1))
        nxt_read = np.zeros(len(atom), bool)
        nxt_read[:-1] = (atom[1:] == atom[:-1]) & self.ev_read[1:]
        dead_atoms, dead_units = atom[~nxt_read], unit[~nxt_read]     # next access a write, or none
        outs = {v["name"] for v in self.sim.xm.iomap["outputs"]}
        readers: dict[str, int] = {}
        for i, u in enumerate(self.units):
            for n in u.host_in:
                readers[n] = i
        units = []
        for i, u in enumerate(self.units):
            hk = tuple(n for n in (*u.host_in, *u.host_out) if n not in outs and readers.get(n, -1) <= i)
            units.append(replace(u, kill=np.sort(dead_atoms[dead_units == i]), host_kill=hk))
        self.units = tuple(units)

    # ---------------------------------------------------------------- golden
    def record(self, feeds: dict) -> Trace:
        """Run ``feeds`` unit by unit on a fresh machine, recording each unit's bytes."""
        sim = self.sim
        env = sim._fresh(feeds)
        sim.static_dirty = False
        reads, writes = [], []
        self._applied, self._changed = [], set()
        for i, u in enumerate(self.units):
            reads.append(tuple(v.copy() for v in self.rviews[i]))
            self._exec(u, env, ())
            writes.append(tuple(v.copy() for v in self.wviews[i]))
        outs = {v["name"]: env[v["name"]] for v in sim.xm.iomap["outputs"]}
        return Trace(tuple(reads), tuple(writes), dict(env), outs)

    def _exec(self, u: Unit, env: dict, flips: tuple) -> None:
        sim, sg = self.sim, self.sim.xm.subgraphs[u.k]
        if u.kind == "cpu":
            sim._cpu(u.k, sg, env)
        elif u.kind == "enter":
            sim._enter(u.k, sg, env, None)
        elif u.kind == "leave":
            sim._leave(sg, env)
        else:
            by: dict[int, list] = {}
            for f in flips:
                by.setdefault(f.step, []).append(f)
            ops, changed = sim._ops, self._changed
            for step in range(u.first, u.end):
                ireg = ()
                for f in by.get(step, ()):
                    if f.storage.value == "IREG":
                        ireg += (f,)
                    else:
                        sim._flip(f, changed)
                        self._applied.append(f)
                if ireg or step in changed:
                    bind(sim._fetch(step, ireg), sim.arena, *sim.bank_arrays, sim.scratch)()
                else:
                    ops[step]()

    # ---------------------------------------------------------------- a faulty run
    def run(self, trace: Trace, flips: tuple[BitFlip, ...]) -> FlowRun | None:
        """The faulty run of ``flips`` against ``trace``; raises DpuTrap as ``execute`` does;
        None where an instruction flip changes what the instruction addresses."""
        if not flips or any(f.storage.value not in DATA_STORAGES + CODE_STORAGES or f.step not in self.step_unit
                            for f in flips):
            return None
        forced = self._corrupted(flips)
        if forced is None:
            return None
        sim = self.sim
        if sim.static_dirty:                       # another run left flips in INSTR / PARAM
            np.copyto(sim.arena[:self.param[1]], sim._template[:self.param[1]])
            sim.static_dirty = False
        flips = tuple(sorted(flips, key=lambda f: f.step))
        self._applied, self._changed = [], set()
        try:
            return self._run(trace, flips, forced)
        finally:
            for f in self._applied:
                if f.storage.value in ("PARAM", "INSTR"):
                    sim.arena[sim.regions[f.storage][0] + f.byte] ^= np.uint8(1 << f.bit)

    def _corrupted(self, flips: tuple) -> set[int] | None:
        """The units holding an instruction the flips corrupt before it is fetched (they must
        run); None where one decodes to other operand spans than the original."""
        raw: dict[int, bytearray] = {}
        xm, n = self.sim.xm, len(self.sim.xm.instrs)
        for f in flips:
            i = f.byte // _INSTR_BYTES if f.storage.value == "INSTR" else f.step
            if f.storage.value not in CODE_STORAGES or i < f.step or i >= n:
                continue
            b = raw.setdefault(i, bytearray(xm.instr_bytes[i * _INSTR_BYTES:(i + 1) * _INSTR_BYTES]))
            b[f.byte % _INSTR_BYTES] ^= 1 << f.bit
        for i, b in raw.items():
            if i not in self.step_unit:
                return None
            try:
                ins = isa.decode(bytes(b), i)
                isa.check(ins, i, self.sim.banks, self.sim.readable, self.sim.writable, self.sim.dw_bank)
            except LscInputError:                      # it traps when fetched, as in a full run
                continue
            if isa.operands(ins) != isa.operands(xm.instrs[i]):
                return None
        return {self.step_unit[i] for i in raw}

    def _run(self, trace: Trace, flips: tuple, forced: set[int]) -> FlowRun:
        sim, dirty = self.sim, self.dirty
        dirty[:] = False
        nd, hdirty, env, steps = 0, set(), dict(trace.host), 0
        u0, last = self.step_unit[flips[0].step], max(self.step_unit[flips[-1].step], *forced, -1)
        for i in range(u0, len(self.units)):
            u = self.units[i]
            mine = tuple(f for f in flips if u.first <= f.step < u.end) if i <= last else ()
            for f in mine:
                nd += self._mark(trace, i, f)
            if mine or i in forced or (nd and len(u.in_atoms) and dirty[u.in_atoms].any()) \
                    or (hdirty and any(n in hdirty for n in u.host_in)):
                self._refresh(trace.reads[i], self.rviews[i], u.reads)
                self._exec(u, env, mine)
                steps += u.end - u.first if u.kind == "dpu" else 0
                hdirty.difference_update(u.host_out)
                hdirty.update(n for n in u.host_out if not same_bits(env[n], trace.host[n]))
                nd += self._written(trace.writes[i], self.wviews[i], u)
            elif nd and len(u.w_atoms):
                nd -= int(np.count_nonzero(dirty[u.w_atoms]))
                dirty[u.w_atoms] = False
            for n in u.host_out:
                if n not in hdirty:
                    env[n] = trace.host[n]
            if nd and len(u.kill):
                nd -= int(np.count_nonzero(dirty[u.kill]))
                dirty[u.kill] = False
            hdirty.difference_update(u.host_kill)
            if i >= last and not nd and not hdirty:
                nxt = next((v.first for v in self.units[i + 1:] if v.kind == "dpu"), len(sim.xm.instrs))
                return FlowRun({}, steps, nxt)
        return FlowRun({v["name"]: env[v["name"]] for v in sim.xm.iomap["outputs"]}, steps, None)

    def _refresh(self, golden: tuple[np.ndarray, ...], views: tuple[np.ndarray, ...], sp: Spans) -> None:
        """The clean bytes of these read rows set to the golden run's (dirty atoms keep the
        faulty run's bytes)."""
        dirty = self.dirty
        for view, g, atoms, lens in zip(views, golden, sp.atoms, sp.lens):
            d = dirty[atoms]
            if not d.any():
                np.copyto(view, g)
            elif not d.all():
                m = np.repeat(~d, lens).reshape(view.shape)
                view[m] = g[m]

    def _written(self, golden: tuple[np.ndarray, ...], views: tuple[np.ndarray, ...], u: Unit) -> int:
        """The atoms of the rows this unit wrote marked dirty where a row's bytes differ from
        the golden run's (a whole row run at once), clean elsewhere; the change in count."""
        if not len(u.w_atoms):
            return 0
        dirty = self.dirty
        before = int(np.count_nonzero(dirty[u.w_atoms]))
        dirty[u.w_atoms] = False
        for view, g, atoms in zip(views, golden, u.writes.atoms):
            if not _equal(view, g):
                dirty[atoms] = True
        return int(np.count_nonzero(dirty[u.w_atoms])) - before

    def _mark(self, trace: Trace, i: int, f) -> int:
        """Make the atom of an arena flip dirty (its golden bytes at unit ``i``'s start in the
        arena, the simulator flips the bit at its step) where a unit can still read it;
        returns how many atoms became dirty. Bank flips stay inside their unit."""
        sim = self.sim
        if f.storage.value not in ("PARAM", "IO", "WORK"):
            return 0
        b = sim.regions[f.storage][0] + f.byte
        a = int(np.searchsorted(self.breaks, b, side="right")) - 1
        if a < 0 or a >= len(self.dirty) or self.dirty[a]:
            return 0
        lo, hi = self.ev_ptr[a], self.ev_ptr[a + 1]
        units, reads = self.ev_unit[lo:hi], self.ev_read[lo:hi]
        j = int(np.searchsorted(units, i))
        if j >= len(units) or not (units[j] == i or reads[j]):
            return 0                                   # overwritten or never read again
        if f.storage.value != "PARAM":
            x, y = int(self.breaks[a]), int(self.breaks[a + 1])
            writers = [int(v) for v, w in zip(units[:j], self.ev_write[lo:lo + j]) if w]
            sim.arena[x:y] = self._golden_at(trace, writers[-1], x, y) if writers else sim._template[x:y]
        self.dirty[a] = True
        return 1

    def _golden_at(self, trace: Trace, v: int, x: int, y: int) -> np.ndarray:
        """Bytes [x, y) (one atom) as unit ``v`` left them in the golden run (its last write
        row run holding them)."""
        for r, g in zip(reversed(self.units[v].writes.rows), reversed(trace.writes[v])):
            addr, count, length, stride = r
            row, col = divmod(x - addr, stride)
            if 0 <= row < count and col + (y - x) <= length and x >= addr:
                return g[row, col:col + (y - x)]
        raise AssertionError("atom not in its writer's rows")


def _cuts(sim: Simulator, start: int, end: int) -> list[tuple[int, int]]:
    """[start, end) cut at every layer's first and last instruction."""
    marks = {start, end}
    for sg in sim.xm.subgraphs:
        for la in sg.get("layers", []):
            a, n = la["first_instr"], la["n_instr"]
            if n and start <= a < end:
                marks.update((a, min(a + n, end)))
    m = sorted(marks)
    return [(a, b) for a, b in zip(m, m[1:]) if a < b]

