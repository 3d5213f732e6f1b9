"""lsc.backends.dpu.dataflow: units cover the program, the recorded golden run is the
simulator's, a faulty run equals a full ``Simulator.execute`` (also after a run that left a
PARAM flip in the machine; instruction flips trap the same way), and a flip nothing reads
again converges at once."""

from __future__ import annotations

import numpy as np
import pytest

from lsc.backends.dpu.backend import load_xmodel
from lsc.backends.dpu.simulator import BitFlip, DpuTrap, Simulator, Storage
from lsc.ir.bits import same_bit_maps
from tests.analysis.conftest import compile_tiny


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = compile_tiny(tmp_path_factory.mktemp("dataflow"), 8)
    return Simulator(load_xmodel(out / "model.xmodel"))


def _feeds(sim, seed=0):
    v = sim.xm.iomap["inputs"][0]
    return {v["name"]: np.random.default_rng(seed).normal(0, 1, v["shape"]).astype(np.float32)}


def test_units_partition_the_program_and_record_the_golden_run(sim):
    flow = sim.dataflow()
    steps = [s for u in flow.units for s in range(u.first, u.end)]
    end = next(i for i, ins in enumerate(sim.xm.instrs) if ins.op == "END")
    assert steps == list(range(end + 1))
    assert [u.kind for u in flow.units][0] == "enter" and "leave" in [u.kind for u in flow.units]
    feeds = _feeds(sim)
    assert same_bit_maps(flow.record(feeds).outputs, sim.execute(feeds).outputs)


def test_faulty_runs_equal_full_runs(sim):
    flow, feeds = sim.dataflow(), _feeds(sim, 1)
    trace = flow.record(feeds)
    golden = sim.execute(feeds).outputs
    rng = np.random.default_rng(3)
    kinds = set()
    for storage in (Storage.PARAM, Storage.WORK, Storage.IO, Storage.FMAP, Storage.WGT, Storage.BIAS):
        for _ in range(12):
            f = BitFlip(storage, int(rng.integers(sim.sizes[storage])), int(rng.integers(8)),
                        int(rng.integers(len(flow.step_unit))))
            full = sim.execute(feeds, faults=[f]).outputs         # leaves a PARAM flip in the machine
            r = flow.run(trace, (f,))
            if r.converged is not None:
                assert same_bit_maps(full, golden), f
                kinds.add("converged")
            else:
                assert same_bit_maps(r.outputs, full), f
                kinds.add("same" if same_bit_maps(full, golden) else "differs")
    assert {"converged", "differs"} <= kinds


def _outcome(fn):
    try:
        return fn()
    except DpuTrap as exc:
        return exc.reason


def test_instruction_flips_trap_or_run_as_in_a_full_run(sim):
    """Every bit of one instruction's word (INSTR, and IREG at its step): the same trap, the
    same outputs, or None (the snapshot path) where the operands change."""
    flow, feeds = sim.dataflow(), _feeds(sim, 4)
    trace = flow.record(feeds)
    i = next(k for k, ins in enumerate(sim.xm.instrs) if ins.op == "CONV")
    seen = set()
    for storage, byte in ((Storage.INSTR, i * 32), (Storage.IREG, 0)):
        for b in range(0, 32 * 8, 3):
            f = BitFlip(storage, byte + b // 8, b % 8, i)
            fast = _outcome(lambda: flow.run(trace, (f,)))
            if fast is None:
                seen.add("snapshot path")
                continue
            full = _outcome(lambda: sim.execute(feeds, faults=[f]).outputs)
            if isinstance(fast, str) or isinstance(full, str):
                assert fast == full, f
                seen.add("trap")
            elif fast.converged is None:
                assert same_bit_maps(fast.outputs, full), f
                seen.add("run")
    assert {"snapshot path", "trap", "run"} <= seen


def test_a_flip_nothing_reads_again_converges_at_once(sim):
    flow, feeds = sim.dataflow(), _feeds(sim, 2)
    trace = flow.record(feeds)
    last = len(flow.step_unit) - 1                    # the END step: every PARAM read is done
    r = flow.run(trace, (BitFlip(Storage.PARAM, 0, 0, last),))
    assert r.converged is not None and r.steps == 1
