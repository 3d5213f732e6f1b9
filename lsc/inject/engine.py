"""One worker's injections: golden runs per frame and one fault at a time (docs/faults.md).

Fast path, first choice: dataflow-aware resumption (``FaultTarget.run_traced``, for the DPU
``lsc.backends.dpu.dataflow``): the golden run of a frame is recorded unit by unit (a layer's
instructions, a subgraph's entry and exit, a CPU subgraph) and an injection executes only the
units whose inputs its corrupted data reaches, from the flip on; it stops as masked once
nothing that can still matter differs from the golden run. Where the target cannot track a
fault (an instruction flip that changes what the instruction reads or writes), the snapshot
path: the golden run keeps machine snapshots at up to ``snapshots`` layer boundaries (evenly
spread over the program; the first DPU step always); the injection restores the latest
snapshot at or before its step, applies its flips and runs on; at every later boundary (for
a persistent byte, after its last read) the target compares the machine with the golden
snapshot there on every byte still live (``FaultTarget.execute(converge=)``) and the run
stops as masked when they are equal. A mitigated campaign takes the same paths when its
mitigations act only on storage (SECDED, CRC: ``screen`` decides, the run is the plain one),
and the snapshot path through the mitigated run otherwise (clamp, TMR). ``naive`` re-runs
the whole frame from its input instead (the benchmark's and the tests' baseline; every path
gives the same outcomes).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from lsc.backends.base import Detected, FaultTarget
from lsc.errors import LscInputError
from lsc.inject.faults import Fault, Universe
from lsc.inject.host import HOST_STORAGES, HostRunner
from lsc.inject.outcome import Judge, Outcome, Thresholds
from lsc.ir.bits import same_bit_maps

DEFAULT_SNAPSHOTS = 24


@dataclass(frozen=True)
class Result:
    """A fault's outcome (what the campaign database stores): ``steps`` instructions were
    simulated; ``converged`` the boundary its state re-joined the golden run at (or None)."""

    fault_id: int
    outcome: Outcome
    reason: str
    steps: int
    converged: int | None


@dataclass
class Golden:
    feeds: dict
    outputs: dict
    detections: object
    snapshots: dict
    boundaries: list[int]
    cycles: int | None
    trace: object | None = None          # the dataflow record (``FaultTarget.trace``)


def boundaries(target: FaultTarget, k: int) -> list[int]:
    """Up to ``k`` layer-boundary steps, evenly spread over the program's boundaries, the
    first DPU step always included."""
    all_b = sorted({la.first_step for la in target.layers if la.n_steps})
    if not all_b:
        raise LscInputError("the binary has no layer with instructions to inject into")
    if len(all_b) <= k:
        return all_b
    picks = {all_b[round(i * (len(all_b) - 1) / (k - 1))] for i in range(k)} if k > 1 else {all_b[0]}
    return sorted(picks | {all_b[0]})


class Engine:
    """Runs faults on one FaultTarget; ``runner`` (optional) replaces the plain execution (a
    mitigated one: ``runner(target, feeds, flips, resume=, snapshot_at=, converge=) ->
    FaultRun``, ``runner.screen(flips)`` -> (outcome, why) or None decided before running,
    ``runner.plain``: whether a run that passed the screen is the plain one,
    ``runner.boundaries(steps)``: the steps it can take snapshots at). ``dataflow``: try
    ``FaultTarget.run_traced`` first (False: the snapshot path only)."""

    def __init__(self, target: FaultTarget, universe: Universe, frames: list[dict], th: Thresholds,
                 snapshots: int = DEFAULT_SNAPSHOTS, runner: Callable | None = None, dataflow: bool = True):
        self.target, self.u, self.frames, self.th = target, universe, frames, th
        self.runner, self.dataflow = runner, dataflow
        self.bounds = boundaries(target, max(1, snapshots))
        self.persistent = {r.storage for r in target.live if r.persistent}
        self._golden: dict[int, Golden] = {}
        self.judge: Judge | None = None
        self._host = HostRunner(self)

    # ---------------------------------------------------------------- golden
    def golden(self, frame: int) -> Golden:
        if frame not in self._golden:
            feeds = self.frames[frame]
            trace = None
            if self.runner is not None and not self.runner.plain:
                run = self.runner(self.target, feeds, (), snapshot_at=self.runner.boundaries(self.bounds))
            else:
                run = self.target.execute(feeds, snapshot_at=self.bounds)
                trace = self.target.trace(feeds) if self.dataflow else None
            if self.judge is None:
                hw = tuple(int(d) for d in self.target.inputs[0].shape[2:4]) if self.target.inputs else (0, 0)
                self.judge = Judge(run.outputs, hw, self.th)
            self._golden[frame] = Golden(feeds, run.outputs, self.judge.detections(run.outputs),
                                         dict(run.snapshots), sorted(run.snapshots), self.target.cycles(), trace)
        return self._golden[frame]

    # ---------------------------------------------------------------- one fault
    def run(self, fault: Fault, naive: bool = False) -> Result:
        if fault.storage in HOST_STORAGES:
            return Result(fault.id, *self._host.run(fault))
        g = self.golden(fault.frame)
        flips = fault.flips()
        screened = self.runner.screen(flips) if self.runner is not None else None
        if screened is not None:
            return Result(fault.id, screened[0], screened[1], 0, None)
        try:
            if naive:
                run = self.runner(self.target, g.feeds, flips) if self.runner is not None \
                    else self.target.execute(g.feeds, faults=flips)
            else:
                run = self._fast(g, fault, flips)
        except Detected as exc:
            return Result(fault.id, Outcome.DUE, f"detected: {exc.reason}"[:200], 0, None)
        return self._classify(g, fault, run)

    def _fast(self, g: Golden, fault: Fault, flips: tuple):
        """The dataflow path where the target tracks the fault, else the snapshot path (a
        mitigated run with in-run actions: through the runner, flips not deferred: TMR
        assigns an upset to a copy by its step)."""
        if self.runner is None or self.runner.plain:
            run = self.target.run_traced(g.trace, flips) if g.trace is not None else None
            if run is not None:
                return run
            flips = self._deferred(fault, flips)
        start = g.boundaries[bisect.bisect_right(g.boundaries, flips[0].step) - 1]
        converge = self._checks(g, fault, flips[0].step)
        if self.runner is None or self.runner.plain:
            return self.target.execute(start=g.snapshots[start], faults=flips, converge=converge)
        return self.runner(self.target, g.feeds, flips, resume=(start, g.snapshots[start]), converge=converge)

    def _deferred(self, fault: Fault, flips: tuple) -> tuple:
        """A flip of a persistent byte before its first read moved to that read (nothing
        reads the byte in between, so the run is the same and starts later)."""
        first = self.u.first_read(fault.storage, fault.byte)
        if first is None or first <= fault.step:
            return flips
        return tuple(replace(f, step=first) for f in flips)

    def _checks(self, g: Golden, fault: Fault, step: int) -> dict:
        """Every boundary after the fault (a persistent byte: after its last read)."""
        b = g.boundaries
        after = max(step, self.u.last_live_step(fault.storage, fault.byte)) \
            if fault.storage in self.persistent else step
        return {s: g.snapshots[s] for s in b[bisect.bisect_right(b, after):]}

    def _classify(self, g: Golden, fault: Fault, run) -> Result:
        longer = self._too_long(g, fault)
        if longer:
            return Result(fault.id, Outcome.DUE, longer, run.steps, run.converged)
        if run.converged is not None:
            return Result(fault.id, Outcome.MASKED, "state re-joined the golden run", run.steps, run.converged)
        if same_bit_maps(run.outputs, g.outputs):
            return Result(fault.id, Outcome.MASKED, "outputs identical", run.steps, None)
        outcome, why = self.judge.sdc(g.detections, run.outputs)
        return Result(fault.id, outcome, why, run.steps, None)

    def _too_long(self, g: Golden, fault: Fault) -> str:
        if fault.storage not in ("INSTR", "IREG") or not g.cycles:
            return ""
        cycles = self.target.cycles(fault.flips())
        if cycles is not None and cycles > self.th.due_cycles * g.cycles:
            return f"run of {cycles} cycles > {self.th.due_cycles:g} x golden {g.cycles}"
        return ""


def load_engine(out_dir: Path, config) -> Engine:
    """An Engine for ``out_dir`` and a campaign's settings (what a worker builds)."""
    from lsc.inject.campaign import open_target

    target, universe, frames = open_target(out_dir, config)
    return Engine(target, universe, frames, config.thresholds, config.snapshots,
                  runner=config.runner(target, out_dir, frames))
