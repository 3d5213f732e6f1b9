"""The fault model and the deterministic fault list of a campaign (docs/faults.md).

Occurrence model: an upset hits any bit of any storage at any time of a frame, uniformly over
storage bits × time (the DPU's frame time from the cycle model). The campaign samples only
where and when a flip can matter, the backend's live ranges (``FaultTarget.live``); the rest
of storage × time is masked by construction and enters the figures as exposure, so
``rate × live exposure / total exposure`` is the rate under the uniform model.

- Exposure of a live range, in bit·s: its bits × the frame time its steps take, each
  instruction's share of the frame (from the cycle model) ∝ its duration; a persistent range (INSTR, PARAM: the value stays in
  DDR across frames) is exposed for the whole frame: an upset after its last read reaches
  the next frame, present from its start (step 0), and one before its first read acts
  there (the engine starts it from the snapshot before that read). The step is drawn in
  proportion to each instruction's duration (the cycle model's per-instruction time).
- Fault models: ``seu`` one bit; ``mbu2`` two adjacent bits of one byte (b, b + 1 for the
  lower bit b in 0..6; its exposure counts the 7 lower-bit sites per byte).
- Strata (``--strata``): any combination of ``storage``, ``layer``, ``bit`` (``uniform``:
  one stratum). Each stratum's faults are drawn ∝ exposure inside it.
- Host storages (``lsc.inject.host``: HOST_IN, HOST_OUT, POST): their ranges' "steps" are
  host stages; their time is the measured host stages' (``host.HostModel``), their whole
  frame the host stages plus the DPU frame (the DPU storages keep the DPU frame).
- Determinism: fault ``i`` of stratum ``h`` comes from its own generator seeded by
  sha256(binary sha256, frames, seed, strata, fault model) and (h, i); its frame is
  ``i mod frames``. The list does not depend on workers, executor or how many faults run.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property
from enum import Enum
from typing import Sequence

import numpy as np

from lsc.backends.base import FaultTarget, Flip, LiveIndex, LiveRange, StorageMap
from lsc.errors import LscInputError
from lsc.inject.host import HOST_STORAGES, HostModel, host_model

DIMENSIONS = ("storage", "layer", "bit")
SHARED = "(shared)"                 # layer key of bytes no single layer owns


class FaultModel(str, Enum):
    SEU = "seu"
    MBU2 = "mbu2"

    @property
    def positions(self) -> int:
        """Bit positions a fault can start at in one byte."""
        return 8 if self is FaultModel.SEU else 7

    @property
    def width(self) -> int:
        return 1 if self is FaultModel.SEU else 2


def parse_fault_model(text: str) -> FaultModel:
    try:
        return FaultModel(text)
    except ValueError:
        raise LscInputError(f"unknown --fault-model {text!r} (known: seu, mbu2)") from None


def parse_strata(text: str) -> tuple[str, ...]:
    """``--strata`` → its dimensions in canonical order (() for ``uniform``)."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if parts == ["uniform"]:
        return ()
    bad = [p for p in parts if p not in DIMENSIONS]
    if bad or not parts:
        raise LscInputError(f"unknown --strata {text!r} (known: uniform or a comma list of "
                            f"{', '.join(DIMENSIONS)})")
    return tuple(d for d in DIMENSIONS if d in parts)


@dataclass(frozen=True)
class Fault:
    """One planned upset: ``id`` orders the campaign (round-robin over strata)."""

    id: int
    stratum: int
    index: int
    frame: int
    storage: str
    byte: int
    bit: int
    width: int
    step: int
    layer: str

    def flips(self) -> tuple[Flip, ...]:
        return tuple(Flip(self.storage, self.byte, self.bit + k, self.step) for k in range(self.width))


@dataclass(frozen=True)
class Stratum:
    """A part of live storage × time: ``key`` names it; exposures in bit·s; ``population``
    the fault sites (start bit × byte × step) in it; ``n`` the faults planned."""

    index: int
    key: str
    storage: str | None
    layer: str | None
    bit: int | None
    live_exposure: float
    population: int
    n: int


class Universe:
    """Live ranges with their exposure and step weights (what sampling draws from)."""

    def __init__(self, target: FaultTarget, smap: StorageMap, model: FaultModel):
        self.target, self.model = target, model
        cyc = np.array(smap.step_cycles, dtype=np.float64).reshape(-1, 2)
        if len(cyc) != target.n_steps:
            raise LscInputError(f"storage map times {len(cyc)} steps, the binary has {target.n_steps}")
        self.hz = smap.clock_mhz * 1e6
        self.frame_seconds = float(cyc[:, 1].max()) / self.hz if len(cyc) else 0.0
        self.step_cum = np.concatenate([[0.0], np.cumsum(np.maximum(cyc[:, 1] - cyc[:, 0], 1.0))])
        self.cyc = cyc
        self._index = LiveIndex(target.live)
        self._host: HostModel | None | bool = False          # built when sampling first needs it

    @property
    def host(self) -> HostModel | None:
        """The host storages' model (None: the target has no host side); measured host stage
        times are read from (or, the first time, recorded into) OUT_DIR."""
        if self._host is False:
            self._host = host_model(self.target, self.frame_seconds)
        return self._host

    @property
    def storages(self) -> dict[str, int]:
        """Every storage's bytes: the target's and the host storages."""
        return {**self.target.storages, **(self.host.plan.sizes if self.host else {})}

    @cached_property
    def ranges(self) -> tuple[LiveRange, ...]:
        return tuple(self.target.live) + (tuple(self.host.plan.ranges()) if self.host else ())

    @cached_property
    def seconds(self) -> np.ndarray:
        return np.array([self._seconds(r) for r in self.ranges])

    @cached_property
    def sites_steps(self) -> np.ndarray:
        return np.array([self._steps(r) if r.persistent else r.last_step - r.first_step + 1 for r in self.ranges])

    def _steps(self, r: LiveRange) -> int:
        return len(self.host.plan.stages) if r.storage in HOST_STORAGES else self.target.n_steps

    def _seconds(self, r: LiveRange) -> float:
        """The frame time a range covers: the whole frame when persistent, else its steps'
        shares (each instruction's share of the frame ∝ its duration, so ranges that do not
        share steps never count the same time twice, even where the engines overlap); a host
        range: its host stages' measured time."""
        if r.storage in HOST_STORAGES:
            return self.host.range_seconds(r)
        if r.persistent or self.step_cum[-1] == 0:
            return self.frame_seconds
        share = (self.step_cum[r.last_step + 1] - self.step_cum[r.first_step]) / self.step_cum[-1]
        return float(share) * self.frame_seconds

    def exposure(self, r_index: int, per_position: bool = False) -> float:
        """bit·s of range ``r_index`` over every start-bit position (or one)."""
        r = self.ranges[r_index]
        return r.nbytes * (1 if per_position else self.model.positions) * float(self.seconds[r_index])

    def total_exposure(self, storage: str) -> float:
        """bit·s of a whole storage over the frame (live and dead; a host storage: over the
        host frame)."""
        if storage in HOST_STORAGES:
            return self.storages[storage] * self.model.positions * self.host.frame_seconds
        return self.target.storages[storage] * self.model.positions * self.frame_seconds

    def live_exposure(self, storage: str) -> float:
        return sum(self.exposure(i) for i, r in enumerate(self.ranges) if r.storage == storage)

    def last_live_step(self, storage: str, byte: int) -> int:
        """The last step a flip of this byte can matter at (−1: never live)."""
        return self._index.last_live_step(storage, byte)

    def first_read(self, storage: str, byte: int) -> int | None:
        """The first read of a persistent byte (None: not persistent or never read)."""
        return self._index.first_read(storage, byte)

    def _weighted_step(self, first: int, last: int, u: float) -> int:
        lo, hi = self.step_cum[first], self.step_cum[last + 1]
        s = int(np.searchsorted(self.step_cum, lo + u * (hi - lo), side="right")) - 1
        return min(max(s, first), last)

    def draw_step(self, r: LiveRange, u: float) -> int:
        """The step of an upset drawn at time fraction ``u`` of the range. A persistent
        range is exposed the whole frame: an upset after its last read reaches the next
        frame, present from its start: step 0. A host range: its host stage."""
        if r.storage in HOST_STORAGES:
            return self.host.draw_stage(r, u)
        if not r.persistent:
            return self._weighted_step(r.first_step, r.last_step, u)
        s = self._weighted_step(0, self.target.n_steps - 1, u)
        return s if s <= r.last_step else 0


def _cell(r: LiveRange, dims: Sequence[str]) -> tuple:
    return tuple(r.storage if d == "storage" else (r.layer or SHARED) for d in dims if d != "bit")


def build_strata(u: Universe, dims: Sequence[str], storages: Sequence[str],
                 sizes) -> tuple[list[Stratum], list[np.ndarray]]:
    """The strata over the live ranges of ``storages`` and, per stratum, the indices of its
    ranges; ``sizes(population) -> n`` sets each stratum's fault count."""
    cells: dict[tuple, list[int]] = {}
    for i, r in enumerate(u.ranges):
        if r.storage in storages and r.nbytes > 0:
            cells.setdefault(_cell(r, dims), []).append(i)
    bits = range(u.model.positions) if "bit" in dims else [None]
    strata, members = [], []
    for cell in sorted(cells):
        idx = np.array(cells[cell], np.int64)
        named = dict(zip([d for d in dims if d != "bit"], cell))
        for b in bits:
            per = 1 if b is not None else u.model.positions
            pop = int(sum(u.ranges[i].nbytes * per * u.sites_steps[i] for i in idx))
            live = float(sum(u.exposure(i, b is not None) for i in idx))
            key = "|".join([*map(str, cell), *([f"bit{b}"] if b is not None else [])]) or "all"
            strata.append(Stratum(len(strata), key, named.get("storage"), named.get("layer"), b, live, pop,
                                  int(sizes(pop))))
            members.append(idx)
    if not strata:
        raise LscInputError("no live storage to inject into (check --storages)")
    return strata, members


def campaign_key(sha256: str, frames: int, seed: int, dims: Sequence[str], model: FaultModel,
                 storages: Sequence[str]) -> list[int]:
    """The seed words of a campaign's fault list."""
    text = f"{sha256}|{frames}|{seed}|{','.join(dims) or 'uniform'}|{model.value}|{','.join(storages)}"
    digest = hashlib.sha256(text.encode()).digest()
    return [int.from_bytes(digest[k:k + 4], "little") for k in range(0, 16, 4)]


def cumulative(u: Universe, members: np.ndarray) -> np.ndarray:
    """Cumulative exposure of a stratum's ranges (what ``draw`` picks a range by)."""
    return np.cumsum([u.exposure(int(i), True) for i in members])


def draw(u: Universe, stratum: Stratum, members: np.ndarray, cum: np.ndarray, key: list[int], index: int,
         frames: int, n_strata: int) -> Fault:
    """Fault ``index`` of ``stratum`` (its own generator: a prefix of a list is the shorter list)."""
    rng = np.random.default_rng([*key, stratum.index, index])
    x, y, z = rng.random(3)
    bit = stratum.bit if stratum.bit is not None else int(rng.integers(u.model.positions))
    j = members[min(int(np.searchsorted(cum, x * cum[-1], side="right")), len(members) - 1)]
    r = u.ranges[j]
    byte = r.offset + min(int(y * r.nbytes), r.nbytes - 1)
    return Fault(index * n_strata + stratum.index, stratum.index, index, index % frames, r.storage, byte, bit,
                 u.model.width, u.draw_step(r, float(z)), r.layer or SHARED)


def plan(u: Universe, strata: Sequence[Stratum], members: Sequence[np.ndarray], key: list[int],
         frames: int) -> list[Fault]:
    """Every fault of the campaign in id order."""
    faults = []
    for s in strata:
        cum = cumulative(u, members[s.index])
        faults += [draw(u, s, members[s.index], cum, key, i, frames, len(strata)) for i in range(s.n)]
    return sorted(faults, key=lambda f: f.id)
