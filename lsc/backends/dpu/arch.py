"""The DPU numbers the tiler, simulator and cycle model share (one place), read from target data.

Every value comes from the target data file (``lsc/backends/dpu/targets/*.json``): bank sizes
(``banks``), conv parallelism (``parallelism``) and the timing constants (``timing``: each
entry ``{"value": v, "source": "..."}``, the source a primary document or the word
"assumption" with its reason). The dataclass defaults are the B4096 file's values, so
``Arch()`` is the default target without reading a file.

Derived: ``ddr_gbps`` = min(AXI data ports × port width × clock, SoC DDR bandwidth) — what
the core can draw from DDR (PG338: the data ports run at ``m_axi_dpu_aclk``, the DPU clock).
``clock_mhz`` / ``ddr_gbps`` may be overridden (``with_overrides``), and ``timing_report``
says which values were used and where each comes from.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

from lsc.errors import LscInputError

#: timing entries of a target file → Arch fields (all required, each with value and source).
TIMING_FIELDS = {
    "clock_mhz": "clock_mhz",
    "axi_data_ports": "axi_data_ports",
    "axi_port_bits": "axi_port_bits",
    "soc_ddr_gbps": "soc_ddr_gbps",
    "ddr_burst_bytes": "ddr_burst_bytes",
    "misc_pixel_parallel": "misc_pixel_parallel",
    "instruction_overhead_cycles": "instr_overhead_cycles",
}


@dataclass(frozen=True)
class Arch:
    name: str = "DPUCZDX8G_ISA1_B4096"
    pixel_parallel: int = 8        # PP
    icp: int = 16                  # input-channel parallelism
    ocp: int = 16                  # output-channel parallelism
    fmap_bank_bytes: int = 2 * 8 * 16 * 2048     # 512 KiB feature maps
    wgt_bank_bytes: int = 16 * 16 * 2048         # 512 KiB conv weights
    bias_bank_bytes: int = 32 * 1024             # 32 KiB bias
    dw_wgt_bytes: int = 32 * 1024                # depthwise weights (limit inside WGT bank)
    clock_mhz: float = 300.0
    axi_data_ports: int = 2
    axi_port_bits: int = 128
    soc_ddr_gbps: float = 19.2
    ddr_burst_bytes: int = 64
    misc_pixel_parallel: int = 4
    instr_overhead_cycles: int = 16
    ddr_override_gbps: float | None = None
    sources: dict = field(default_factory=dict, compare=False, hash=False)

    def bank_sizes(self) -> tuple[int, int, int]:
        return self.fmap_bank_bytes, self.wgt_bank_bytes, self.bias_bank_bytes

    @property
    def port_gbps(self) -> float:
        """What the AXI data ports move at the DPU clock (GB/s)."""
        return self.axi_data_ports * self.axi_port_bits / 8 * self.clock_mhz * 1e6 / 1e9

    @property
    def ddr_gbps(self) -> float:
        """DDR bandwidth the core can draw (GB/s): the override, else min(ports, SoC DDR)."""
        if self.ddr_override_gbps is not None:
            return self.ddr_override_gbps
        return min(self.port_gbps, self.soc_ddr_gbps)

    @property
    def bytes_per_cycle(self) -> float:
        return self.ddr_gbps * 1e9 / (self.clock_mhz * 1e6)

    def with_overrides(self, clock_mhz: float | None = None, ddr_gbps: float | None = None) -> "Arch":
        """The same core at another clock and/or DDR bandwidth (``--backend-option``)."""
        kw: dict = {}
        if clock_mhz:
            kw["clock_mhz"] = float(clock_mhz)
        if ddr_gbps:
            kw["ddr_override_gbps"] = float(ddr_gbps)
        return replace(self, **kw) if kw else self

    def timing(self) -> dict:
        """The timing values the cycle model uses (what META records)."""
        return {"clock_mhz": self.clock_mhz, "ddr_gbps": round(self.ddr_gbps, 6),
                "misc_pixel_parallel": self.misc_pixel_parallel, "ddr_burst_bytes": self.ddr_burst_bytes,
                "instruction_overhead_cycles": self.instr_overhead_cycles}

    def timing_report(self) -> dict:
        """Every constant the latency estimate used, with its value and source."""
        src = self.sources
        out = {k: {"value": getattr(self, f), "source": src.get(k, "lsc default (B4096 target file)")}
               for k, f in TIMING_FIELDS.items()}
        out["conv_parallelism"] = {"value": {"pp": self.pixel_parallel, "icp": self.icp, "ocp": self.ocp},
                                   "source": src.get("parallelism", "lsc default (B4096 target file)")}
        if self.clock_mhz != src.get("_clock_mhz", self.clock_mhz):
            out["clock_mhz"]["source"] = "override (clock_mhz backend option)"
        out["ddr_gbps"] = {"value": round(self.ddr_gbps, 6), "source": (
            "override (ddr_gbps backend option)" if self.ddr_override_gbps is not None else
            "derived: min(axi_data_ports x axi_port_bits / 8 x clock_mhz, soc_ddr_gbps)")}
        return out


_TARGET_JSON = Path(__file__).with_name("targets") / "dpuczdx8g-isa1-b4096.json"


def default_arch() -> Arch:
    """The B4096 target file's numbers (the dataclass defaults when the file is absent)."""
    if not _TARGET_JSON.is_file():
        return Arch()
    try:
        data = json.loads(_TARGET_JSON.read_text())
    except (OSError, ValueError):
        return Arch()
    return arch_from_data(data)


def _timing(data: dict) -> tuple[dict, dict]:
    """``timing`` entries → (Arch keyword values, sources); LscInputError on a malformed one."""
    timing = data.get("timing")
    if timing is None:
        return {}, {}
    if not isinstance(timing, dict):
        raise LscInputError("target file: timing must be an object")
    kw, src = {}, {}
    for key, fname in TIMING_FIELDS.items():
        e = timing.get(key)
        if not (isinstance(e, dict) and isinstance(e.get("value"), (int, float)) and not isinstance(e["value"], bool)
                and e["value"] > 0 and isinstance(e.get("source"), str) and e["source"].strip()):
            raise LscInputError(f"target file: timing.{key} must be {{\"value\": a positive number, "
                                f"\"source\": a citation or 'assumption: ...'}}")
        kw[fname] = e["value"]
        src[key] = e["source"]
    extra = set(timing) - set(TIMING_FIELDS)
    if extra:
        raise LscInputError(f"target file: unknown timing entry {sorted(extra)[0]!r}")
    src["_clock_mhz"] = kw["clock_mhz"]
    return kw, src


def arch_from_data(data: dict, name: str | None = None) -> Arch:
    """An Arch from a target data file's dict (``banks`` byte sizes, ``parallelism`` pp/icp/ocp,
    ``timing`` constants with sources)."""
    kw: dict = {"name": name} if name else {}
    if isinstance(data, dict) and isinstance(data.get("name"), str) and not name:
        kw["name"] = data["name"]
    banks = data.get("banks", {}) if isinstance(data, dict) else {}
    par = data.get("parallelism", {}) if isinstance(data, dict) else {}
    for key, fname in (("feature_map_bytes", "fmap_bank_bytes"), ("weights_bytes", "wgt_bank_bytes"),
                       ("bias_bytes", "bias_bank_bytes"), ("depthwise_weights_bytes", "dw_wgt_bytes")):
        if isinstance(banks.get(key), int) and banks[key] > 0:
            kw[fname] = banks[key]
    for key, fname in (("pp", "pixel_parallel"), ("icp", "icp"), ("ocp", "ocp")):
        if isinstance(par.get(key), int) and par[key] > 0:
            kw[fname] = par[key]
    tkw, src = _timing(data) if isinstance(data, dict) else ({}, {})
    kw.update(tkw)
    if isinstance(data, dict) and data.get("sources"):
        src["parallelism"] = data["sources"][0]
    return Arch(**kw, sources=src)


def arch_from_meta(meta: dict) -> Arch:
    """The Arch an xmodel was costed with: META ``parallelism``, ``banks`` and ``timing``
    (validated by ``container.read``; absent entries take the B4096 values)."""
    par, banks, timing = meta.get("parallelism", {}), meta.get("banks", {}), meta.get("timing", {})
    kw = {f: par[k] for k, f in (("pp", "pixel_parallel"), ("icp", "icp"), ("ocp", "ocp")) if k in par}
    kw.update({f: banks[k] for k, f in (("fmap", "fmap_bank_bytes"), ("wgt", "wgt_bank_bytes"),
                                          ("bias", "bias_bank_bytes"), ("dw_wgt", "dw_wgt_bytes")) if k in banks})
    for key, fname in (("clock_mhz", "clock_mhz"), ("misc_pixel_parallel", "misc_pixel_parallel"),
                       ("ddr_burst_bytes", "ddr_burst_bytes"), ("instruction_overhead_cycles", "instr_overhead_cycles")):
        if key in timing:
            kw[fname] = timing[key]
    if "ddr_gbps" in timing:
        kw["ddr_override_gbps"] = float(timing["ddr_gbps"])
    return Arch(**kw, sources={"_from": "xmodel META"})
