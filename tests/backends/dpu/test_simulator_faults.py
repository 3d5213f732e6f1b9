"""The simulator's storage-level fault-injection API (docs/simulator.md): storages and their
sizes, snapshots and resume, the BitFlip schedule, traps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dpu_models import all_ops_model
from lsc.backends.dpu import isa
from lsc.backends.dpu.backend import XmodelCompiler
from lsc.backends.dpu.container import banks_of, read
from lsc.backends.dpu.simulator import BitFlip, DpuTrap, MachineState, Simulator, Storage, storage_sizes
from lsc.errors import LscInputError


@pytest.fixture(scope="module")
def machine():
    _, q, feeds = all_ops_model(act="HardSwish")
    blob, _ = XmodelCompiler().compile(q)
    sim = Simulator(read(blob))
    return sim, feeds, sim.run(feeds)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


def _dpu_steps(sim):
    return sorted(sim.subgraph_of)


def test_storage_sizes_come_from_the_binary(machine):
    sim, _, _ = machine
    xm = sim.xm
    sizes = storage_sizes(xm)
    assert set(sizes) == set(Storage)
    assert sizes[Storage.INSTR] == len(xm.instr_bytes) == isa.INSTR_BYTES * len(xm.instrs)
    assert sizes[Storage.PARAM] == len(xm.params)
    assert sizes[Storage.IO] == xm.region("IO")[1] and sizes[Storage.WORK] == xm.region("WORK")[1]
    assert (sizes[Storage.FMAP], sizes[Storage.WGT], sizes[Storage.BIAS]) == banks_of(xm.meta)
    assert sizes[Storage.IREG] == isa.INSTR_BYTES
    assert sim.sizes == sizes


def test_resumed_runs_are_bit_identical_and_cost_the_steps_left(machine):
    sim, feeds, clean = machine
    steps = _dpu_steps(sim)
    total = len(sim.xm.instrs)
    picks = [steps[0], steps[1], steps[len(steps) // 3], steps[len(steps) // 2], steps[-1]]
    straight = sim.execute(feeds, snapshot_at=picks)
    assert _same(straight.outputs, clean) and straight.steps == total
    assert sorted(straight.snapshots) == picks
    for t in picks:
        st = straight.snapshots[t]
        assert isinstance(st, MachineState) and st.step == t and st.executed == t
        res = sim.resume(st)
        assert _same(res.outputs, clean), t
        assert res.steps == total - t                     # only the instructions left run
    # a state survives other runs in between (copy on snapshot) and can be resumed twice
    mid = straight.snapshots[picks[3]]
    sim.run(feeds, faults=[BitFlip(Storage.FMAP, 0, 3, picks[1])])
    assert _same(sim.resume(mid).outputs, clean) and _same(sim.resume(mid).outputs, clean)


def test_snapshots_are_frozen_copies(machine):
    sim, feeds, _ = machine
    st = sim.execute(feeds, snapshot_at=[_dpu_steps(sim)[5]]).snapshots[_dpu_steps(sim)[5]]
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.step = 0
    for arr in (st.arena, st.fmap, st.wgt, st.bias, *(v for _, v in st.host)):
        assert not arr.flags.writeable
        assert not np.shares_memory(arr, sim.arena) and not any(np.shares_memory(arr, b) for b in sim.bank_arrays)
    assert sim.storage_bytes(st, Storage.WGT) is st.wgt
    o, n = sim.regions[Storage.PARAM]
    np.testing.assert_array_equal(sim.storage_bytes(st, Storage.PARAM), st.arena[o:o + n])
    raw = sim.storage_bytes(st, Storage.IREG).tobytes()
    assert isa.decode(raw).op == sim.xm.instrs[st.step].op


def _first_load_to(sim, bank: int, addr0: int = 0) -> int:
    return next(i for i in _dpu_steps(sim) if sim.xm.instrs[i].op == "LOAD"
                and sim.xm.instrs[i].f["bank"] == bank and sim.xm.instrs[i].f["bank_addr"] == addr0)


def test_flip_in_a_dead_byte_is_masked(machine):
    sim, feeds, clean = machine
    t = _first_load_to(sim, 0)
    # FMAP byte 0 right before a LOAD overwrites it: dead at that time
    assert _same(sim.run(feeds, faults=[BitFlip(Storage.FMAP, 0, 7, t)]), clean)
    # the last byte of the weight bank: above every weight tile of this small model
    assert _same(sim.run(feeds, faults=[BitFlip(Storage.WGT, sim.sizes[Storage.WGT] - 1, 0, 0)]), clean)


def test_flip_in_a_weight_byte_changes_the_output(machine):
    sim, feeds, clean = machine
    pw = {p["key"]: p for p in sim.xm.memplan["params"]}
    conv = next(la for sg in sim.xm.subgraphs for la in sg.get("layers", []) if la["kind"] == "conv")
    w = pw[f"{conv['name']}.w"]
    byte = w["offset"] - sim.regions[Storage.PARAM][0]
    faulty = sim.run(feeds, faults=[BitFlip(Storage.PARAM, byte, 6, 0)])
    assert not _same(faulty, clean)
    # the same weight flipped in the on-chip bank after its LOAD propagates too
    t = _first_load_to(sim, 1)
    assert sim.xm.instrs[t].f["ddr_addr"] == w["offset"]
    assert not _same(sim.run(feeds, faults=[BitFlip(Storage.WGT, 0, 6, t + 1)]), clean)
    assert _same(sim.run(feeds), clean)                    # nothing persists between runs


def test_flip_in_an_opcode_is_a_trap(machine):
    sim, feeds, clean = machine
    t = _dpu_steps(sim)[3]
    with pytest.raises(DpuTrap, match="unknown opcode") as ei:
        sim.run(feeds, faults=[BitFlip(Storage.INSTR, t * isa.INSTR_BYTES, 7, 0)])
    assert ei.value.step == t and isinstance(ei.value, LscInputError)
    with pytest.raises(DpuTrap, match="unknown opcode"):
        sim.run(feeds, faults=[BitFlip(Storage.IREG, 0, 7, t)])
    # a set reserved bit of a LOAD (word 7 holds no LOAD field) is rejected too
    load = next(i for i in _dpu_steps(sim) if sim.xm.instrs[i].op == "LOAD")
    with pytest.raises(DpuTrap, match="reserved"):
        sim.run(feeds, faults=[BitFlip(Storage.IREG, 31, 0, load)])
    # END turned into a LOAD of nothing: its operand check fails
    end = next(i for i in _dpu_steps(sim) if sim.xm.instrs[i].op == "END")
    with pytest.raises(DpuTrap, match=f"step {end}"):
        sim.run(feeds, faults=[BitFlip(Storage.INSTR, end * isa.INSTR_BYTES, 0, 0)])


def test_ireg_flip_hits_one_execution_instr_flip_persists(machine):
    sim, feeds, clean = machine
    conv = next(i for i in _dpu_steps(sim) if sim.xm.instrs[i].op == "CONV")
    # CONV word 4 bit 16 is shift_cut's lowest bit: the instruction still decodes, computes differently
    byte, bit = 4 * 4 + 2, 0
    a = sim.run(feeds, faults=[BitFlip(Storage.IREG, byte, bit, conv)])
    b = sim.run(feeds, faults=[BitFlip(Storage.INSTR, conv * isa.INSTR_BYTES + byte, bit, 0)])
    assert not _same(a, clean) and _same(a, b)
    # a flip after the instruction ran changes nothing
    assert _same(sim.run(feeds, faults=[BitFlip(Storage.INSTR, conv * isa.INSTR_BYTES + byte, bit, conv + 1)]),
                 clean)


def test_faulty_resume_equals_faulty_straight_run(machine):
    sim, feeds, clean = machine
    steps = _dpu_steps(sim)
    t = steps[len(steps) // 2]
    st = sim.execute(feeds, snapshot_at=[t]).snapshots[t]
    for f in (BitFlip(Storage.FMAP, 5, 6, t), BitFlip(Storage.WORK, 17, 7, t + 2),
              BitFlip(Storage.BIAS, 1, 5, t + 1), BitFlip(Storage.INSTR, (t + 3) * isa.INSTR_BYTES + 9, 0, t)):
        try:
            want = sim.run(feeds, faults=[f])
        except DpuTrap as exc:
            with pytest.raises(DpuTrap, match=str(exc.step)):
                sim.resume(st, faults=[f])
            continue
        assert _same(sim.resume(st, faults=[f]).outputs, want), f
    # a snapshot taken after an INSTR flip resumes with that corruption still in place
    conv = next(i for i in steps if i > t and sim.xm.instrs[i].op == "CONV")
    f = BitFlip(Storage.INSTR, conv * isa.INSTR_BYTES + 4 * 4 + 2, 0, 0)      # its shift_cut's lowest bit
    corrupt = sim.execute(feeds, faults=[f], snapshot_at=[t])
    assert not _same(corrupt.outputs, clean)
    assert _same(sim.resume(corrupt.snapshots[t]).outputs, corrupt.outputs)


@pytest.mark.parametrize("flip, what", [
    (BitFlip(Storage.PARAM, -1, 0, 0), "byte"),
    (BitFlip(Storage.FMAP, 1 << 30, 0, 0), "byte"),
    (BitFlip(Storage.IREG, 32, 0, 0), "byte"),
    (BitFlip(Storage.WGT, 0, 8, 0), "bit"),
    (BitFlip(Storage.BIAS, 0, 0, 1 << 20), "step"),
    (BitFlip("FMAP", 0, 0, 0), "BitFlip of a Storage"),
])
def test_out_of_range_faults_are_input_errors(machine, flip, what):
    sim, feeds, _ = machine
    with pytest.raises(LscInputError, match=what):
        sim.run(feeds, faults=[flip])


def test_bad_resume_requests_are_input_errors(machine):
    sim, feeds, _ = machine
    steps = _dpu_steps(sim)
    st = sim.execute(feeds, snapshot_at=[steps[4]]).snapshots[steps[4]]
    with pytest.raises(LscInputError, match="before the start state"):
        sim.resume(st, faults=[BitFlip(Storage.FMAP, 0, 0, steps[3])])
    with pytest.raises(LscInputError, match="does not belong"):
        sim.resume(dataclasses.replace(st, fmap=st.fmap[:-1]))
    with pytest.raises(LscInputError, match="snapshot steps"):
        sim.execute(feeds, snapshot_at=[len(sim.xm.instrs)])
    with pytest.raises(LscInputError, match="GEMM engine"):
        Simulator(sim.xm, gemm="blas")


def test_flip_in_a_dependency_token_is_a_trap(machine):
    """A CONV that gives one more token to another engine leaves it untaken at END: the token
    check the loader runs fails, so the DPU would not finish cleanly (DUE)."""
    sim, feeds, clean = machine
    conv = next(i for i in _dpu_steps(sim) if sim.xm.instrs[i].op == "CONV")
    sig = sim.xm.instrs[conv].f["dep_signal"]
    y = next(e for e in range(len(isa.ENGINES)) if isa.ENGINES[e] != "CONV" and not sig >> e & 1)
    byte = 5 * 4 + 3                                 # word 5 bits 28..31: dep_signal
    with pytest.raises(DpuTrap, match="token"):
        sim.run(feeds, faults=[BitFlip(Storage.IREG, byte, 4 + y, conv)])
    # the layer-id field changes neither engine nor tokens: it runs, and computes the same
    assert _same(sim.run(feeds, faults=[BitFlip(Storage.IREG, 1, 0, conv)]), clean)


def test_every_sampled_instruction_flip_runs_or_traps(machine):
    """Seeded sample of single-bit flips over the whole instruction stream (IREG, resumed from
    a snapshot just before each): the run completes or raises DpuTrap, nothing else."""
    sim, feeds, clean = machine
    rng = np.random.default_rng(0)
    steps = _dpu_steps(sim)
    picks = sorted({int(steps[i]) for i in rng.integers(0, len(steps), 12)})
    states = sim.execute(feeds, snapshot_at=picks).snapshots
    outcomes = {"masked": 0, "sdc": 0, "due": 0}
    for t in picks:
        for byte, bit in zip(rng.integers(0, isa.INSTR_BYTES, 12), rng.integers(0, 8, 12)):
            try:
                res = sim.resume(states[t], faults=[BitFlip(Storage.IREG, int(byte), int(bit), t)])
            except DpuTrap:
                outcomes["due"] += 1
                continue
            outcomes["masked" if _same(res.outputs, clean) else "sdc"] += 1
    assert sum(outcomes.values()) == 12 * len(picks)
    assert outcomes["due"] > 0 and outcomes["masked"] > 0
