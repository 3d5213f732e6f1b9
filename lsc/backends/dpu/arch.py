"""B4096 hardware numbers the lowering, simulator and cycle model share (one place).

Values come from /work/shared/reference/dpu-target.md (AMD PG338 and the Vitis AI target
file ``DPUCZDX8G_ISA1_B4096.prototxt``). If the target data file written by the target
module exists (``targets/dpuczdx8g-isa1-b4096.json``) and carries a ``banks`` or
``parallelism`` entry, those values win, so other DPU sizes are new data, not new code.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path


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
    ddr_gbps: float = 6.4                        # GB/s the core can draw from DDR

    def bank_sizes(self) -> tuple[int, int, int]:
        return self.fmap_bank_bytes, self.wgt_bank_bytes, self.bias_bank_bytes


_TARGET_JSON = Path(__file__).with_name("targets") / "dpuczdx8g-isa1-b4096.json"


def default_arch() -> Arch:
    """The B4096 numbers, overridden by the target data file's ``banks``/``parallelism``."""
    if not _TARGET_JSON.is_file():
        return Arch()
    try:
        data = json.loads(_TARGET_JSON.read_text())
    except (OSError, ValueError):
        return Arch()
    return arch_from_data(data)


def arch_from_data(data: dict, name: str | None = None) -> Arch:
    """An Arch from a target data file's dict (``banks`` byte sizes, ``parallelism`` pp/icp/ocp)."""
    kw = {"name": name} if name else {}
    if isinstance(data, dict) and isinstance(data.get("name"), str) and not name:
        kw["name"] = data["name"]
    banks = data.get("banks", {}) if isinstance(data, dict) else {}
    par = data.get("parallelism", {}) if isinstance(data, dict) else {}
    for key, field in (("feature_map_bytes", "fmap_bank_bytes"), ("weights_bytes", "wgt_bank_bytes"),
                       ("bias_bytes", "bias_bank_bytes"), ("depthwise_weights_bytes", "dw_wgt_bytes")):
        if isinstance(banks.get(key), int) and banks[key] > 0:
            kw[field] = banks[key]
    for key, field in (("pp", "pixel_parallel"), ("icp", "icp"), ("ocp", "ocp")):
        if isinstance(par.get(key), int) and par[key] > 0:
            kw[field] = par[key]
    return Arch(**kw)
