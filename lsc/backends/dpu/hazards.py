"""Dependency tokens between the DPU's engines: derive them, check them, give the schedule graph.

Machine model (docs/isa.md, "Engines and dependency tokens"): every instruction but END runs
on one of four engines (``isa.ENGINE_OF``: LOAD, SAVE, CONV, MISC). Each engine takes its
instructions in program order, one at a time; engines run concurrently. An instruction with
bit X of ``dep_wait`` starts only after it took one token from engine X; one with bit Y of
``dep_signal`` gives engine Y one token when it completes. Tokens are counted per (from, to)
pair, so the k-th waiter of X→E takes the token of the k-th signaller of X→E. END is a
barrier: it completes when every engine is idle, and no token may be left over.

Two instructions on different engines are *ordered* when a chain of engine order and tokens
leads from one to the other. ``check`` rejects a program in which two unordered instructions
touch the same bytes (of a bank or of the arena) and one of them writes: the hardware could
run them either way round, so the result would depend on timing. A checked program therefore
computes the same bytes in every schedule the tokens allow, in particular in program order,
which is how the simulator runs it. ``assign_tokens`` gives a program the fewest tokens that
order every such pair (for each conflict, one token from the latest conflicting instruction
of the other engine, unless the pair is already ordered).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from lsc.backends.dpu import isa
from lsc.errors import LscInputError

ENGINE_INDEX = {name: k for k, name in enumerate(isa.ENGINES)}
N_ENGINES = len(isa.ENGINES)


@dataclass(frozen=True)
class Graph:
    """The schedule graph of a checked program: per instruction its engine index (None for
    END) and the instructions that must complete before it starts besides its engine
    predecessor (token senders; for END every engine's last instruction)."""

    engine: tuple[int | None, ...]
    preds: tuple[tuple[int, ...], ...]


def _rows(sp: isa.Span, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """Start and end of the rows of ``sp`` that meet [lo, hi)."""
    k0 = max(0, (lo - sp.addr - sp.length) // sp.stride) if sp.count > 1 else 0
    k1 = min(sp.count, (hi - sp.addr) // sp.stride + 1) if sp.count > 1 else 1
    starts = sp.addr + np.arange(k0, k1, dtype=np.int64) * sp.stride
    return starts, starts + sp.length


def overlap(a: isa.Span, b: isa.Span) -> bool:
    """Whether two spans of the same space share a byte."""
    lo, hi = max(a.addr, b.addr), min(a.end, b.end)
    if lo >= hi:
        return False
    if (a.count == 1 or a.stride == a.length) and (b.count == 1 or b.stride == b.length):
        return True
    sa, ea = _rows(a, lo, hi)
    sb, eb = _rows(b, lo, hi)
    k = np.searchsorted(eb, sa, side="right")
    hit = k < len(sb)
    return bool(np.any(sb[k[hit]] < ea[hit]))


def conflict(x: tuple[isa.Span, ...], y: tuple[isa.Span, ...]) -> tuple[isa.Span, isa.Span] | None:
    """The first pair of spans of two instructions that touch a common byte, one writing."""
    for a in x:
        for b in y:
            if a.space == b.space and (a.write or b.write) and overlap(a, b):
                return a, b
    return None


def _engine(ins: isa.Instr) -> int | None:
    name = isa.ENGINE_OF[ins.op]
    return None if name is None else ENGINE_INDEX[name]


class _Walk:
    """Program-order walk with vector clocks: ``clock[j][X]`` = how many instructions of engine
    X are ordered before (or are) instruction j."""

    def __init__(self, instrs: list[isa.Instr]):
        self.instrs = instrs
        self.spans = [isa.operands(i) for i in instrs]
        self.engine = [_engine(i) for i in instrs]
        self.clock: list[list[int]] = [[0] * N_ENGINES for _ in instrs]
        self.hist: list[list[int]] = [[] for _ in range(N_ENGINES)]
        self.last = [-1] * N_ENGINES
        self.floor = [0] * N_ENGINES
        self.preds: list[list[int]] = [[] for _ in instrs]

    def start(self, j: int) -> list[int]:
        e = self.engine[j]
        prev = self.last[e]
        return list(self.floor) if prev < 0 else [max(a, b) for a, b in zip(self.floor, self.clock[prev])]

    def order_after(self, j: int, vc: list[int], i: int) -> None:
        vc[:] = [max(a, b) for a, b in zip(vc, self.clock[i])]
        self.preds[j].append(i)

    def race(self, j: int, vc: list[int], x: int) -> int | None:
        """The latest instruction of engine ``x`` unordered with ``j`` that conflicts with it."""
        for i in reversed(self.hist[x][vc[x]:]):
            if conflict(self.spans[i], self.spans[j]):
                return i
        return None

    def finish(self, j: int, vc: list[int]) -> None:
        e = self.engine[j]
        self.hist[e].append(j)
        vc[e] = len(self.hist[e])
        self.clock[j] = vc
        self.last[e] = j

    def barrier(self, j: int) -> None:
        self.floor = [len(h) for h in self.hist]
        self.clock[j] = list(self.floor)
        self.preds[j] = [i for i in self.last if i >= 0]

    def graph(self) -> Graph:
        return Graph(tuple(self.engine), tuple(tuple(p) for p in self.preds))


def assign_tokens(instrs: list[isa.Instr]) -> None:
    """Set ``dep_wait`` / ``dep_signal`` of every instruction (in place) to the tokens that
    order each conflicting pair of instructions on different engines."""
    for ins in instrs:
        ins.f["dep_wait"] = ins.f["dep_signal"] = 0
    w = _Walk(instrs)
    for j, ins in enumerate(instrs):
        if w.engine[j] is None:
            w.barrier(j)
            continue
        e, vc = w.engine[j], w.start(j)
        for x in range(N_ENGINES):
            if x == e:
                continue
            i = w.race(j, vc, x)
            if i is not None:
                instrs[i].f["dep_signal"] |= 1 << e
                ins.f["dep_wait"] |= 1 << x
                w.order_after(j, vc, i)
        w.finish(j, vc)


def _describe(j: int, ins: isa.Instr, sp: isa.Span) -> str:
    return f"instruction {j} ({ins.op}) {'writes' if sp.write else 'reads'} {sp.space} [{sp.addr}, {sp.end})"


def check(instrs: list[isa.Instr]) -> Graph:
    """Raise LscInputError on a token no earlier instruction gives, a token left over at END,
    or two unordered instructions touching the same bytes with one writing; else the
    program's schedule graph."""
    w = _Walk(instrs)
    tokens: dict[tuple[int, int], deque[int]] = {(x, y): deque() for x in range(N_ENGINES) for y in range(N_ENGINES)}
    for j, ins in enumerate(instrs):
        e, f = w.engine[j], ins.f
        if e is None:
            if f.get("dep_wait") or f.get("dep_signal"):
                raise LscInputError(f"instruction {j} (END): END takes and gives no tokens")
            left = [(x, y, len(q)) for (x, y), q in tokens.items() if q]
            if left:
                x, y, n = left[0]
                raise LscInputError(f"instruction {j} (END): {n} token(s) from {isa.ENGINES[x]} to "
                                    f"{isa.ENGINES[y]} never taken")
            w.barrier(j)
            continue
        if f["dep_signal"] >> e & 1 or f["dep_wait"] >> e & 1:
            raise LscInputError(f"instruction {j} ({ins.op}): a token to or from its own engine {isa.ENGINES[e]}")
        vc = w.start(j)
        for x in range(N_ENGINES):
            if f["dep_wait"] >> x & 1:
                if not tokens[(x, e)]:
                    raise LscInputError(f"instruction {j} ({ins.op}) waits for a token from {isa.ENGINES[x]} "
                                        f"that no earlier instruction gives")
                w.order_after(j, vc, tokens[(x, e)].popleft())
        for x in range(N_ENGINES):
            i = None if x == e else w.race(j, vc, x)
            if i is not None:
                a, b = conflict(w.spans[i], w.spans[j])
                raise LscInputError(f"hazard: {_describe(j, ins, b)} while {_describe(i, instrs[i], a)} "
                                    f"on engine {isa.ENGINES[x]} may not have finished (no token orders them)")
        w.finish(j, vc)
        for y in range(N_ENGINES):
            if f["dep_signal"] >> y & 1:
                tokens[(e, y)].append(j)
    left = [(x, y) for (x, y), q in tokens.items() if q]
    if left:
        x, y = left[0]
        raise LscInputError(f"token(s) from {isa.ENGINES[x]} to {isa.ENGINES[y]} never taken (no END after them)")
    return w.graph()
