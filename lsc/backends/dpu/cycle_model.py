"""Cycle estimate per instruction on B4096-class DPUs, per layer and in total.

Model (an estimate, not a measurement):
- CONV / DECONV on the conv engine: the engine covers PP output pixels × ICP input channels ×
  OCP output channels per cycle, so
  ``cycles = ceil(OH·OW / PP) · ceil(IC / ICP) · ceil(OC / OCP) · KH · KW``
  (utilization = MACs / (cycles · PP · ICP · OCP) shows the waste of partial tiles).
- DWCONV / POOL / ELEW / ACT / UPSAMPLE on the misc (ALU) engine with PP pixels × ICP channels per
  cycle: ``ceil(pixels / PP) · ceil(C / ICP) · taps`` (taps = KH·KW; 1 for ELEW / UPSAMPLE,
  ELEW counts the output pixels).
- LOAD / SAVE: ``bytes / (DDR bandwidth / clock)`` cycles.
- A layer's latency is ``max(compute, DDR)``: the DPU overlaps transfers with compute
  (double buffering), so the slower of the two bounds the layer. Total = Σ layers.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import ceil

from lsc.backends.dpu import isa
from lsc.backends.dpu.arch import Arch


@dataclass
class Estimate:
    clock_mhz: float
    ddr_gbps: float
    per_layer: list[dict]
    total_cycles: int

    @property
    def total_ms(self) -> float:
        return self.total_cycles / (self.clock_mhz * 1e3)

    def to_json(self) -> dict:
        return {"clock_mhz": self.clock_mhz, "ddr_gbps": self.ddr_gbps, "total_cycles": self.total_cycles,
                "latency_ms": round(self.total_ms, 6), "per_layer": self.per_layer}


def instr_cost(ins: isa.Instr, arch: Arch, bytes_per_cycle: float) -> tuple[int, int, int]:
    """(compute cycles, ddr cycles, MACs) of one instruction."""
    f, op = ins.f, ins.op
    pp, icp, ocp = arch.pixel_parallel, arch.icp, arch.ocp
    if op in ("LOAD", "SAVE"):
        return 0, ceil(f["count"] * f["length"] / bytes_per_cycle), 0
    if op in ("CONV", "DECONV"):
        if op == "CONV":
            pix, taps = f["out_h"] * f["out_w"], f["kh"] * f["kw"]
        else:
            pix, taps = f["in_h"] * f["in_w"], f["kh"] * f["kw"]
        macs = pix * taps * f["in_c"] * f["out_c"]
        return ceil(pix / pp) * ceil(f["in_c"] / icp) * ceil(f["out_c"] / ocp) * taps, 0, macs
    if op == "DWCONV":
        pix, taps = f["out_h"] * f["out_w"], f["kh"] * f["kw"]
        return ceil(pix / pp) * ceil(f["out_c"] / icp) * taps, 0, pix * taps * f["out_c"]
    if op == "POOL":
        pix = f["out_h"] * f["out_w"]
        return ceil(pix / pp) * ceil(f["c"] / icp) * f["kh"] * f["kw"], 0, 0
    if op in ("ELEW", "ACT"):
        return ceil(f["n"] / (pp * icp)), 0, 0
    if op == "UPSAMPLE":
        pix = f["in_h"] * f["in_w"] * f["fh"] * f["fw"]
        return ceil(pix / pp) * ceil(f["c"] / icp), 0, 0
    return 0, 0, 0


def estimate(instrs: list[isa.Instr], layer_names: dict[int, str], arch: Arch,
             clock_mhz: float | None = None, ddr_gbps: float | None = None) -> Estimate:
    clock = clock_mhz or arch.clock_mhz
    bw = ddr_gbps or arch.ddr_gbps
    bpc = bw * 1e9 / (clock * 1e6)
    layers: dict[int, dict] = {}
    for ins in instrs:
        if ins.op == "END":
            continue
        c, d, m = instr_cost(ins, arch, bpc)
        lid = ins.f["layer"]
        e = layers.setdefault(lid, {"layer": lid, "name": layer_names.get(lid, str(lid)), "compute_cycles": 0,
                                    "ddr_cycles": 0, "macs": 0, "instructions": 0})
        e["compute_cycles"] += c
        e["ddr_cycles"] += d
        e["macs"] += m
        e["instructions"] += 1
    peak = arch.pixel_parallel * arch.icp * arch.ocp
    total = 0
    out = []
    for lid in sorted(layers):
        e = layers[lid]
        e["cycles"] = max(e["compute_cycles"], e["ddr_cycles"])
        e["bound"] = "ddr" if e["ddr_cycles"] > e["compute_cycles"] else "compute"
        e["utilization"] = round(e["macs"] / (e["cycles"] * peak), 4) if e["cycles"] and e["macs"] else 0.0
        e["latency_us"] = round(e["cycles"] / clock, 3)
        total += e["cycles"]
        out.append(e)
    return Estimate(clock, bw, out, total)
