"""DPU latency: an event simulation of the engines over the emitted instruction stream.

No formula beside the program: the model runs the program's own schedule graph
(``hazards.check``: engine order, dependency tokens, END barriers) on four engines with the
target's constants (``arch.Arch``, from the target data file; docs/isa.md "Cycle model").

Duration of one instruction = ``instruction_overhead_cycles`` + its work:
- CONV / DECONV (conv engine, PP × ICP × OCP MACs per cycle, PP pixels of one output row):
  ``ceil(OW/PP)·OH · ceil(IC/ICP) · ceil(OC/OCP) · KH·KW`` (DECONV: over the input pixels).
- DWCONV / POOL (misc engine, ``misc_pixel_parallel`` (MPP) pixels of a row × ICP channels):
  ``ceil(OW/MPP)·OH · ceil(C/ICP) · KH·KW``; UPSAMPLE ``ceil(IW·FW/MPP)·IH·FH · ceil(C/ICP)``;
  ELEW / ACT (flat runs of ``n`` bytes) ``ceil(n / (MPP·ICP))``.
- LOAD / SAVE: the bytes moved, each DDR row rounded up to whole ``ddr_burst_bytes`` bursts (a
  DDR-contiguous transfer is one row), at ``ddr_gbps / clock`` bytes per cycle.

Engines take their instructions in program order, one at a time; an instruction starts when
its engine is free and every instruction it depends on has completed; LOAD and SAVE share
the core's DDR bandwidth (one transfer at a time, granted in order of start time). END waits
for every engine. A layer's ``cycles`` is its share of the wall clock: each stretch of time
split equally among the layers running an instruction in it, so the layers sum to the total.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import ceil

from lsc.backends.dpu import hazards, isa
from lsc.backends.dpu.arch import Arch

DDR_ENGINES = frozenset({hazards.ENGINE_INDEX["LOAD"], hazards.ENGINE_INDEX["SAVE"]})


@dataclass
class Estimate:
    clock_mhz: float
    ddr_gbps: float
    per_layer: list[dict]
    total_cycles: int
    serial_cycles: int = 0
    engine_cycles: dict = field(default_factory=dict)
    timeline: list[tuple[int, int]] = field(default_factory=list, repr=False)
    constants: dict = field(default_factory=dict)

    @property
    def total_ms(self) -> float:
        return self.total_cycles / (self.clock_mhz * 1e3)

    def to_json(self) -> dict:
        return {"clock_mhz": self.clock_mhz, "ddr_gbps": round(self.ddr_gbps, 6), "total_cycles": self.total_cycles,
                "latency_ms": round(self.total_ms, 6), "serial_cycles": self.serial_cycles,
                "overlap_saving": round(1 - self.total_cycles / self.serial_cycles, 4) if self.serial_cycles else 0.0,
                "engine_cycles": self.engine_cycles, "constants": self.constants, "per_layer": self.per_layer}


def _conv(f: dict, a: Arch) -> tuple[int, int]:
    taps = f["kh"] * f["kw"]
    tiles = ceil(f["in_c"] / a.icp) * ceil(f["out_c"] / a.ocp) * taps
    return ceil(f["out_w"] / a.pixel_parallel) * f["out_h"] * tiles, f["out_h"] * f["out_w"] * taps * f["in_c"] * f["out_c"]


def _deconv(f: dict, a: Arch) -> tuple[int, int]:
    taps = f["kh"] * f["kw"]
    tiles = ceil(f["in_c"] / a.icp) * ceil(f["out_c"] / a.ocp) * taps
    return ceil(f["in_w"] / a.pixel_parallel) * f["in_h"] * tiles, f["in_h"] * f["in_w"] * taps * f["in_c"] * f["out_c"]


def _dwconv(f: dict, a: Arch) -> tuple[int, int]:
    taps = f["kh"] * f["kw"]
    cyc = ceil(f["out_w"] / a.misc_pixel_parallel) * f["out_h"] * ceil(f["out_c"] / a.icp) * taps
    return cyc, f["out_h"] * f["out_w"] * taps * f["out_c"]


def _pool(f: dict, a: Arch) -> tuple[int, int]:
    return ceil(f["out_w"] / a.misc_pixel_parallel) * f["out_h"] * ceil(f["c"] / a.icp) * f["kh"] * f["kw"], 0


def _flat(f: dict, a: Arch) -> tuple[int, int]:
    return ceil(f["n"] / (a.misc_pixel_parallel * a.icp)), 0


def _upsample(f: dict, a: Arch) -> tuple[int, int]:
    rows, width = f["in_h"] * f["fh"], f["in_w"] * f["fw"]
    return ceil(width / a.misc_pixel_parallel) * rows * ceil(f["c"] / a.icp), 0


#: compute work per opcode: (cycles on its engine, MACs).
_WORK = {"CONV": _conv, "DECONV": _deconv, "DWCONV": _dwconv, "POOL": _pool, "ELEW": _flat, "ACT": _flat,
         "UPSAMPLE": _upsample}


def ddr_bytes(ins: isa.Instr, burst: int) -> int:
    """Bytes a LOAD/SAVE costs on DDR: each DDR row rounded up to whole bursts (a transfer
    contiguous in DDR is one row)."""
    f = ins.f
    if f["count"] == 1 or f["ddr_stride"] == f["length"]:
        return ceil(f["count"] * f["length"] / burst) * burst
    return f["count"] * ceil(f["length"] / burst) * burst


def instr_cost(ins: isa.Instr, arch: Arch, bytes_per_cycle: float) -> tuple[int, int, int]:
    """(compute cycles, DDR cycles, MACs) of one instruction's work, without the per-instruction
    overhead."""
    if ins.op in ("LOAD", "SAVE"):
        return 0, ceil(ddr_bytes(ins, arch.ddr_burst_bytes) / bytes_per_cycle), 0
    if ins.op in _WORK:
        c, m = _WORK[ins.op](ins.f, arch)
        return c, 0, m
    return 0, 0, 0


def duration(ins: isa.Instr, arch: Arch, bytes_per_cycle: float) -> int:
    """Cycles ``ins`` occupies its engine (END: 0, it is a barrier)."""
    if ins.op == "END":
        return 0
    c, d, _ = instr_cost(ins, arch, bytes_per_cycle)
    return arch.instr_overhead_cycles + c + d


def simulate(instrs: list[isa.Instr], arch: Arch, bytes_per_cycle: float,
             graph: hazards.Graph | None = None) -> list[tuple[int, int]]:
    """(start, end) cycle of every instruction under the program's schedule graph."""
    graph = graph or hazards.check(instrs)
    dur = [duration(i, arch, bytes_per_cycle) for i in instrs]
    times: list[tuple[int, int] | None] = [None] * len(instrs)
    t0, lo = 0, 0
    for hi in [k + 1 for k, i in enumerate(instrs) if i.op == "END"] + [len(instrs)]:
        if hi > lo:
            t0 = _segment(range(lo, hi), graph, dur, times, t0)
        lo = hi
    return times


def _segment(steps: range, graph: hazards.Graph, dur: list[int], times: list, t0: int) -> int:
    """Schedule one END-delimited segment starting at ``t0``; returns its finish time."""
    queues = {e: [j for j in steps if graph.engine[j] == e] for e in range(hazards.N_ENGINES)}
    ptr = dict.fromkeys(queues, 0)
    free = dict.fromkeys(queues, t0)
    ddr_free, finish = t0, t0
    while True:
        best = None
        for e, q in queues.items():
            if ptr[e] == len(q):
                continue
            j = q[ptr[e]]
            if any(times[p] is None for p in graph.preds[j]):
                continue
            start = max([free[e]] + [times[p][1] for p in graph.preds[j]])
            if e in DDR_ENGINES:
                start = max(start, ddr_free)
            if best is None or (start, j) < best[:2]:
                best = (start, j, e)
        if best is None:
            break
        start, j, e = best
        end = start + dur[j]
        times[j], free[e], ptr[e] = (start, end), end, ptr[e] + 1
        if e in DDR_ENGINES:
            ddr_free = end
        finish = max(finish, end)
    for j in steps:
        if times[j] is None:                       # END (on no engine): the barrier
            times[j] = (finish, finish)
    return finish


def wall_shares(instrs: list[isa.Instr], times: list[tuple[int, int]]) -> dict[int, int]:
    """Layer id → its share of the wall clock: every stretch of time is split equally (in
    whole cycles, the remainder to the lowest layer ids) among the layers with an instruction
    running in it; a stretch with none running goes to the next layer to start. The shares sum
    to the total."""
    events = sorted({t for j, t2 in enumerate(times) if instrs[j].op != "END" for t in t2})
    starts = sorted((t[0], j) for j, t in enumerate(times) if instrs[j].op != "END")
    out: dict[int, int] = {}
    running: dict[int, int] = {}                       # instruction -> its layer
    k = 0
    for a, b in zip(events, events[1:]):
        while k < len(starts) and starts[k][0] <= a:
            j = starts[k][1]
            running[j] = instrs[j].f["layer"]
            k += 1
        running = {j: lid for j, lid in running.items() if times[j][1] > a}
        lids = sorted(set(running.values())) or [instrs[starts[min(k, len(starts) - 1)][1]].f["layer"]]
        q, r = divmod(b - a, len(lids))
        for n, lid in enumerate(lids):
            out[lid] = out.get(lid, 0) + q + (n < r)
    return out


def estimate(instrs: list[isa.Instr], layer_names: dict[int, str], arch: Arch,
             clock_mhz: float | None = None, ddr_gbps: float | None = None) -> Estimate:
    """Per-layer and total cycles of the program as its schedule graph runs it."""
    arch = arch.with_overrides(clock_mhz, ddr_gbps)
    bpc = arch.bytes_per_cycle
    times = simulate(instrs, arch, bpc)
    peak = {"CONV": arch.pixel_parallel * arch.icp * arch.ocp, "MISC": arch.misc_pixel_parallel * arch.icp}
    layers: dict[int, dict] = {}
    busy = dict.fromkeys(isa.ENGINES, 0)
    for j, ins in enumerate(instrs):
        if ins.op == "END":
            continue
        eng = isa.ENGINE_OF[ins.op]
        lid = ins.f["layer"]
        e = layers.setdefault(lid, {"layer": lid, "name": layer_names.get(lid, str(lid)), "macs": 0,
                                    "instructions": 0, "engine_cycles": dict.fromkeys(isa.ENGINES, 0),
                                    "start_cycle": times[j][0], "end_cycle": 0, "_mac_engine": None})
        d = times[j][1] - times[j][0]
        e["engine_cycles"][eng] += d
        busy[eng] += d
        e["macs"] += instr_cost(ins, arch, bpc)[2]
        e["instructions"] += 1
        e["start_cycle"] = min(e["start_cycle"], times[j][0])
        e["end_cycle"] = max(e["end_cycle"], times[j][1])
        if eng in peak and instr_cost(ins, arch, bpc)[2]:
            e["_mac_engine"] = eng
    shares = wall_shares(instrs, times)
    out = []
    for lid in sorted(layers):
        e = layers[lid]
        ec = e["engine_cycles"]
        e["compute_cycles"], e["ddr_cycles"] = ec["CONV"] + ec["MISC"], ec["LOAD"] + ec["SAVE"]
        e["cycles"] = shares.get(lid, 0)
        e["bound"] = "ddr" if e["ddr_cycles"] > e["compute_cycles"] else "compute"
        eng = e.pop("_mac_engine")
        e["utilization"] = round(e["macs"] / (ec[eng] * peak[eng]), 4) if eng and ec[eng] else 0.0
        e["latency_us"] = round(e["cycles"] / arch.clock_mhz, 3)
        out.append(e)
    total = max((t[1] for t in times), default=0)
    serial = sum(t[1] - t[0] for t in times)
    return Estimate(arch.clock_mhz, arch.ddr_gbps, out, total, serial, busy, times, arch.timing_report())
