"""The emitted schedule: dependency tokens, the hazard check, the event-simulated cycle model
(hand-computed cycle counts), target timing constants with sources, the tightened operand
limits, and overlapped programs bit-identical to serial ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dpu_models import all_ops_model, mid_fallback_model
from lsc.backends.dpu import container, hazards, isa
from lsc.backends.dpu.arch import Arch, arch_from_data
from lsc.backends.dpu.backend import XmodelCompiler, run_xmodel
from lsc.backends.dpu.cycle_model import estimate, simulate
from lsc.backends.dpu.target import TARGETS_DIR, load_target
from lsc.errors import LscInputError

HALF = 256 * 1024                      # half of the B4096 FMAP / WGT bank


@pytest.fixture(scope="module")
def arch():
    a = Arch()
    # The constants every hand count below uses (B4096 defaults = the target file's values).
    assert (a.pixel_parallel, a.icp, a.ocp, a.misc_pixel_parallel) == (8, 16, 16, 4)
    assert a.instr_overhead_cycles == 16 and a.ddr_burst_bytes == 64 and a.bytes_per_cycle == 32.0
    return a


def load(bank, bank_addr, ddr_addr, count, length, ddr_stride=None, bank_stride=None, op="LOAD"):
    return isa.make(op, bank=bank, bank_addr=bank_addr, ddr_addr=ddr_addr, count=count, length=length,
                    ddr_stride=ddr_stride or length, bank_stride=bank_stride or length)


def conv1x1(in_addr, out_addr, h, w, ic, oc, wgt_addr=0, bias_addr=0):
    return isa.make("CONV", kh=1, kw=1, stride_h=1, stride_w=1, in_addr=in_addr, out_addr=out_addr, in_h=h,
                    in_w=w, in_c=ic, out_c=oc, out_h=h, out_w=w, wgt_addr=wgt_addr, bias_addr=bias_addr)


def tokens(instrs):
    hazards.assign_tokens(instrs)
    return instrs


def run(instrs, arch):
    est = estimate(instrs, {0: "layer"}, arch)
    return est, simulate(instrs, arch, arch.bytes_per_cycle)


# ------------------------------------------------------------------ hand-computed cycle counts

def test_one_conv_band(arch):
    """1x1 conv 8x16x16 → 8x16x32, one band. Each instruction: 16 overhead + work.
    LOAD w 512 B = 16 cycles -> 32; LOAD b 128 B -> 4 + 16 = 20; LOAD in 2048 B -> 64 + 16 = 80;
    CONV ceil(16/8)·8 rows · ceil(16/16) · ceil(32/16) = 32 -> 48; SAVE 4096 B -> 128 + 16 = 144.
    One chain: 32 + 20 + 80 + 48 + 144 = 324."""
    prog = tokens([load(1, 0, 0, 1, 512), load(2, 0, 1024, 1, 128), load(0, 0, 2048, 1, 2048),
                   conv1x1(0, 2048, 8, 16, 16, 32), load(0, 2048, 8192, 1, 4096, op="SAVE"), isa.make("END")])
    est, times = run(prog, arch)
    assert times[:5] == [(0, 32), (32, 52), (52, 132), (132, 180), (180, 324)]
    assert est.total_cycles == est.serial_cycles == 324
    (layer,) = est.per_layer
    assert layer["cycles"] == 324 and layer["engine_cycles"] == {"LOAD": 132, "SAVE": 144, "CONV": 48, "MISC": 0}
    assert layer["macs"] == 8 * 16 * 16 * 32 and layer["utilization"] == round(65536 / (48 * 2048), 4)
    assert prog[3].f["dep_wait"] == 1 << hazards.ENGINE_INDEX["LOAD"]      # CONV waits for LOAD in only
    assert prog[2].f["dep_signal"] == 1 << hazards.ENGINE_INDEX["CONV"] and prog[0].f["dep_signal"] == 0


def _two_bands(second_base):
    """The same conv in two 4-row bands; the second band's tile at FMAP ``second_base``."""
    b = second_base
    return tokens([load(1, 0, 0, 1, 512), load(2, 0, 1024, 1, 128),
                   load(0, 0, 2048, 1, 1024), conv1x1(0, 1024, 4, 16, 16, 32),
                   load(0, 1024, 8192, 1, 2048, op="SAVE"),
                   load(0, b, 3072, 1, 1024), conv1x1(b, b + 1024, 4, 16, 16, 32),
                   load(0, b + 1024, 10240, 1, 2048, op="SAVE"), isa.make("END")])


def test_two_band_overlap(arch):
    """Bands: LOAD in 1024 B -> 48, CONV 2·4·2 = 16 -> 32, SAVE 2048 B -> 80; weights 32 + 20.
    Ping-pong (second band at the other FMAP half): LOAD in1 only follows LOAD in0 on the LOAD
    engine: [100, 148) while CONV0 runs [100, 132); SAVE0 is ready at 132 but the DDR is busy
    until 148: [148, 228); CONV1 [148, 180); SAVE1 [228, 308). Serial (both at FMAP 0): LOAD in1
    must wait for CONV0 (it overwrites CONV0's input) and CONV1 for SAVE0 (it overwrites SAVE0's
    source): SAVE0 [132, 212) (ready at 132 like LOAD in1, earlier in program order), LOAD in1
    [212, 260), CONV1 [260, 292), SAVE1 [292, 372)."""
    ping = _two_bands(HALF)
    est, times = run(ping, arch)
    assert times[2:8] == [(52, 100), (100, 132), (148, 228), (100, 148), (148, 180), (228, 308)]
    assert est.total_cycles == 308 and est.serial_cycles == 372
    assert ping[5].f["dep_wait"] == 0                                     # the prefetch waits for nothing
    serial = _two_bands(0)
    est_s, times_s = run(serial, arch)
    assert times_s[4:8] == [(132, 212), (212, 260), (260, 292), (292, 372)]
    assert est_s.total_cycles == est_s.serial_cycles == 372
    assert serial[5].f["dep_wait"] == 1 << hazards.ENGINE_INDEX["CONV"]
    assert serial[6].f["dep_wait"] == (1 << hazards.ENGINE_INDEX["LOAD"]) | (1 << hazards.ENGINE_INDEX["SAVE"])


def test_ddr_bound_pointwise_layer(arch):
    """1x1 conv of one pixel, 256 → 256 channels: weights 65536 B -> 2048 + 16 = 2064, bias
    1024 B -> 48, input 256 B -> 24, CONV ceil(1/8)·1·16·16 = 256 -> 272, SAVE 256 B -> 24:
    2432 cycles, 2160 of them on DDR: DDR-bound."""
    prog = tokens([load(1, 0, 0, 1, 65536), load(2, 0, 65536, 1, 1024), load(0, 0, 66560, 1, 256),
                   conv1x1(0, 256, 1, 1, 256, 256), load(0, 256, 66816, 1, 256, op="SAVE"), isa.make("END")])
    est, _ = run(prog, arch)
    (layer,) = est.per_layer
    assert est.total_cycles == layer["cycles"] == 2432
    assert layer["ddr_cycles"] == 2160 and layer["compute_cycles"] == 272 and layer["bound"] == "ddr"


def test_strided_short_rows_pay_whole_bursts(arch):
    """64 rows of 16 B at a 64 B DDR stride (a channel slice) cost 64 bursts of 64 B = 4096 B
    -> 128 + 16 = 144 cycles; the same 1024 B contiguous cost 32 + 16 = 48."""
    strided = tokens([load(0, 0, 0, 64, 16, ddr_stride=64, bank_stride=16), isa.make("END")])
    flat = tokens([load(0, 0, 0, 1, 1024), isa.make("END")])
    assert run(strided, arch)[0].total_cycles == 144
    assert run(flat, arch)[0].total_cycles == 48


def test_misc_engine_layer(arch):
    """Depthwise 3x3 on 8x10x32 (pad 1) on the misc engine: ceil(10/4)·8 rows · ceil(32/16) · 9
    = 432 -> 448 (the conv engine would take ceil(10/8)·8·2·9 = 288); weights 288 B pay 5 bursts
    = 320 B -> 10 + 16 = 26, bias 128 B -> 20, input 2560 B -> 80 + 16 = 96, SAVE 2560 B -> 96:
    26 + 20 + 96 + 448 + 96 = 686. ELEW add of 1024 bytes: ceil(1024/(4·16)) = 16 -> 32."""
    dw = isa.make("DWCONV", kh=3, kw=3, stride_h=1, stride_w=1, pad_t=1, pad_b=1, pad_l=1, pad_r=1, in_addr=0,
                  out_addr=2560, in_h=8, in_w=10, in_c=32, out_c=32, out_h=8, out_w=10)
    prog = tokens([load(1, 0, 0, 1, 288), load(2, 0, 512, 1, 128), load(0, 0, 1024, 1, 2560), dw,
                   load(0, 2560, 4096, 1, 2560, op="SAVE"), isa.make("END")])
    est, times = run(prog, arch)
    assert times[3] == (142, 590) and est.total_cycles == 686
    assert est.per_layer[0]["engine_cycles"]["MISC"] == 448 and est.per_layer[0]["engine_cycles"]["CONV"] == 0
    elew = tokens([load(0, 0, 0, 1, 1024), load(0, 1024, 1024, 1, 1024),
                   isa.make("ELEW", a_addr=0, b_addr=1024, out_addr=2048, n=1024),
                   load(0, 2048, 2048, 1, 1024, op="SAVE"), isa.make("END")])
    est, times = run(elew, arch)
    assert times[2] == (96, 128) and est.total_cycles == 128 + 48


def test_layers_sum_to_the_total_and_end_is_a_barrier(arch):
    """Two subgraphs: the second starts when the first's END completes; layer cycles add up."""
    a = _two_bands(HALF)
    b = _two_bands(HALF)
    for ins in b:
        if ins.op != "END":
            ins.f["layer"] = 1
    prog = tokens(a + b)
    est = estimate(prog, {0: "a", 1: "b"}, arch)
    assert est.total_cycles == 2 * 308 and [la["cycles"] for la in est.per_layer] == [308, 308]
    assert est.per_layer[1]["start_cycle"] == 308
    # A misc-engine layer on other bytes runs beside the conv layer: ACT of 1024 bytes takes
    # 16 + 16 = 32 cycles from 0; the stretch [0, 32) is split between the two layers.
    act = isa.make("ACT", layer=1, in_addr=0x60000, out_addr=0x70000, n=1024)
    est = estimate(tokens(a[:-1] + [act, isa.make("END")]), {0: "a", 1: "act"}, arch)
    assert est.total_cycles == 308 and [la["cycles"] for la in est.per_layer] == [292, 16]


# ------------------------------------------------------------------ hazard check

def test_hazard_check_rejects_compute_on_an_unfinished_load():
    prog = [load(0, 0, 0, 1, 1024), conv1x1(0, 1024, 4, 16, 16, 32), isa.make("END")]
    with pytest.raises(LscInputError, match=r"hazard: instruction 1 \(CONV\) reads FMAP \[0, 1024\) while "
                                            r"instruction 0 \(LOAD\) writes FMAP \[0, 1024\)"):
        hazards.check(prog)
    tokens(prog)
    hazards.check(prog)                                   # with the token it is accepted
    prog[1].f["dep_wait"] = 0                             # the CONV no longer waits for it
    with pytest.raises(LscInputError, match="hazard: instruction 1"):
        hazards.check(prog)
    left = [load(0, 0, 0, 1, 64), isa.make("END")]
    left[0].f["dep_signal"] = 1 << hazards.ENGINE_INDEX["CONV"]
    with pytest.raises(LscInputError, match="1 token.* from LOAD to CONV never taken"):
        hazards.check(left)
    prog[0].f["dep_signal"] = 0
    prog[1].f["dep_wait"] = 1 << hazards.ENGINE_INDEX["SAVE"]
    with pytest.raises(LscInputError, match="waits for a token from SAVE that no earlier instruction gives"):
        hazards.check(prog)


def test_hazard_check_catches_write_after_read_in_the_arena():
    """A SAVE overwriting arena bytes a LOAD on the other engine may still be reading."""
    prog = [load(0, 0, 0, 1, 64), load(0, 64, 32, 1, 64, op="SAVE"), isa.make("END")]
    with pytest.raises(LscInputError, match=r"SAVE\) writes DDR \[32, 96\) while instruction 0 \(LOAD\) reads DDR"):
        hazards.check(prog)


def test_interleaved_channel_slices_do_not_conflict():
    """Two strided spans in one bounding box that never share a byte (channels 0-15 and 16-31
    of 32-channel pixels) are no hazard; one byte more makes them one."""
    a = isa.Span("DDR", True, 0, 8, 16, 32, "a")
    b = isa.Span("DDR", False, 16, 8, 16, 32, "b")
    assert not hazards.overlap(a, b)
    assert hazards.overlap(isa.Span("DDR", True, 0, 8, 17, 32, "a"), b)
    prog = [load(0, 0, 0, 8, 16, ddr_stride=32, bank_stride=16, op="SAVE"),
            load(0, 256, 16, 8, 16, ddr_stride=32, bank_stride=16), isa.make("END")]
    hazards.check(prog)


def test_container_rejects_a_program_with_a_token_removed():
    _, q, feeds = mid_fallback_model()
    blob, _ = XmodelCompiler().compile(q)
    secs = container.section_bytes(blob)
    instrs = isa.decode_stream(secs["INSTR"])
    k = next(i for i, ins in enumerate(instrs) if ins.op == "CONV" and ins.f["dep_wait"])
    instrs[k].f["dep_wait"] = 0
    raw = dict(secs, INSTR=isa.encode_stream(instrs))
    json_secs = {n: json.loads(raw[n]) if n in container.JSON_SECTIONS else raw[n] for n in raw}
    with pytest.raises(LscInputError, match="invalid xmodel: .*(hazard|never taken)"):
        container.read(container.write(json_secs))


# ------------------------------------------------------------------ overlapped == serial

@pytest.mark.parametrize("make", [lambda: all_ops_model(act="Relu", size=16), mid_fallback_model,
                                  lambda: all_ops_model(act="HardSwish", size=24)])
def test_overlapped_program_is_bit_identical_to_serial_and_faster(make):
    _, q, feeds = make()
    out, reps = {}, {}
    for schedule in ("serial", "overlapped"):
        blob, reps[schedule] = XmodelCompiler().compile(q, cfg={"schedule": schedule})
        assert container.read(blob).meta["schedule"] == schedule
        out[schedule] = run_xmodel(blob, feeds)
    for name, v in out["serial"].items():
        np.testing.assert_array_equal(v, out["overlapped"][name])
    lat = {s: r["estimated_latency"] for s, r in reps.items()}
    assert lat["overlapped"]["total_cycles"] <= lat["serial"]["total_cycles"]
    assert lat["serial"]["total_cycles"] >= 0.95 * lat["serial"]["serial_cycles"]   # serial: barely overlaps


def test_overlap_helps_a_model_with_many_bands():
    """A 64x64 model whose layers need several bands: the ping-pong program is faster."""
    _, q, feeds = all_ops_model(act="Relu", size=64)
    arch = Arch(fmap_bank_bytes=32 * 1024)
    lat = {}
    for schedule in ("serial", "overlapped"):
        blob, rep = XmodelCompiler(arch).compile(q, cfg={"schedule": schedule})
        lat[schedule] = rep["estimated_latency"]["total_cycles"]
        np.testing.assert_array_equal(run_xmodel(blob, feeds)["out"], run_xmodel(blob, feeds)["out"])
    assert lat["overlapped"] < 0.95 * lat["serial"]


# ------------------------------------------------------------------ constants as target data

def test_every_timing_constant_has_a_source():
    for path in sorted(TARGETS_DIR.glob("*.json")):
        timing = json.loads(path.read_text())["timing"]
        assert set(timing) == {"clock_mhz", "axi_data_ports", "axi_port_bits", "soc_ddr_gbps", "ddr_burst_bytes",
                               "misc_pixel_parallel", "instruction_overhead_cycles"}, path.name
        for key, entry in timing.items():
            src = entry["source"]
            assert entry["value"] > 0 and (src.startswith("assumption") or any(
                s in src for s in ("PG338", "UG1354", "Vitis AI", "ZCU10"))), (path.name, key)
        assert timing["instruction_overhead_cycles"]["source"].startswith("assumption")


def test_target_timing_reaches_arch_and_b4096_derives_its_ddr_bandwidth():
    a = arch_from_data(load_target("dpuczdx8g-isa1-b4096").data)
    assert a.ddr_gbps == pytest.approx(2 * 16 * 300e6 / 1e9)            # 2 ports x 128 bit x 300 MHz
    assert a.misc_pixel_parallel == 4
    b512 = arch_from_data(load_target("dpuczdx8g-isa1-b512").data)
    assert b512.misc_pixel_parallel == 2 and b512.pixel_parallel == 4
    bad = json.loads((TARGETS_DIR / "dpuczdx8g-isa1-b4096.json").read_text())
    bad["timing"]["clock_mhz"] = {"value": 300}
    with pytest.raises(LscInputError, match="timing.clock_mhz"):
        arch_from_data(bad)


def test_overrides_and_the_report_records_the_constants_used():
    from lsc.backends import registry

    _, q, _ = mid_fallback_model()
    base = XmodelCompiler().compile(q)[1]["estimated_latency"]
    opts = registry.get("dpu").check_options({"clock_mhz": "150", "ddr_gbps": "4.8"})
    slow = XmodelCompiler().compile(q, cfg=opts)[1]["estimated_latency"]
    assert slow["clock_mhz"] == 150.0 and slow["ddr_gbps"] == 4.8
    assert slow["constants"]["clock_mhz"]["source"].startswith("override")
    assert slow["constants"]["ddr_gbps"]["source"].startswith("override")
    assert base["constants"]["ddr_gbps"]["source"].startswith("derived")
    assert base["constants"]["misc_pixel_parallel"] == {
        "value": 4, "source": json.loads((TARGETS_DIR / "dpuczdx8g-isa1-b4096.json").read_text())
        ["timing"]["misc_pixel_parallel"]["source"]}
    # Half the clock and half the bandwidth: the same cycles, twice the time.
    assert slow["total_cycles"] == base["total_cycles"]
    assert slow["latency_ms"] == round(slow["total_cycles"] / 150e3, 6)
    assert base["latency_ms"] == round(base["total_cycles"] / 300e3, 6)


# ------------------------------------------------------------------ operand limits

def test_check_rejects_eltwise_shifts_outside_the_hardware_range():
    banks = (4096, 4096, 64)
    ok = isa.make("ELEW", a_addr=0, b_addr=1024, out_addr=2048, n=64, shift_a=7, shift_b=0, shift_out=25)
    isa.check(ok, 0, banks, [], [])
    for field, value in (("shift_a", 8), ("shift_b", 9), ("shift_out", 26), ("shift_out", -8)):
        bad = isa.make("ELEW", a_addr=0, b_addr=1024, out_addr=2048, n=64, **{field: value})
        with pytest.raises(LscInputError, match="eltwise range"):
            isa.check(bad, 3, banks, [], [])


def test_check_rejects_depthwise_weights_beyond_the_depthwise_bank():
    banks = (1 << 19, 1 << 19, 1 << 15)
    dw = isa.make("DWCONV", kh=3, kw=3, stride_h=1, stride_w=1, in_h=4, in_w=4, in_c=16, out_c=16, out_h=2,
                  out_w=2, out_addr=4096, wgt_addr=32 * 1024 - 144)
    isa.check(dw, 0, banks, [], [], dw_wgt=32 * 1024)                  # the last 144 bytes of the 32 KiB bank
    dw.f["wgt_addr"] += 16
    isa.check(dw, 0, banks, [], [])                                    # inside WGT, so fine without the limit
    with pytest.raises(LscInputError, match="outside its depthwise weight bank of 32768 bytes"):
        isa.check(dw, 1, banks, [], [], dw_wgt=32 * 1024)


def test_inspect_recosts_with_the_constants_the_binary_records():
    from lsc.backends.dpu.inspect import inspect_json

    _, q, _ = mid_fallback_model()
    blob, rep = XmodelCompiler().compile(q, cfg={"clock_mhz": 150.0, "ddr_gbps": 4.8})
    assert container.read(blob).meta["timing"]["ddr_gbps"] == 4.8
    assert inspect_json(blob)["estimated_latency_ms"] == round(rep["estimated_latency"]["latency_ms"], 4)
    assert any("[wait " in line for line in inspect_json(blob)["instructions"])   # tokens in the listing


def test_weight_chunks_are_whole_channel_tiles_and_change_no_output():
    """With a 2 KiB WGT bank a 3x3 16→16 conv (2304 weight bytes) runs in chunks of half the
    bank: 1024 // 144 = 7 channels, rounded down to a multiple of OCP 4 = 4 (only the last
    chunk may be partial); the outputs equal the default tiling's."""
    _, q, feeds = all_ops_model(act="Relu", size=16)
    ref = run_xmodel(XmodelCompiler().compile(q)[0], feeds)
    blob, _ = XmodelCompiler(Arch(ocp=4, wgt_bank_bytes=2048)).compile(q)
    xm = container.read(blob)
    chunks = [ins.f["out_c"] for ins in xm.instrs if ins.op == "CONV" and ins.f["kh"] == 3 and ins.f["in_c"] == 16]
    assert chunks == [4, 4, 4, 4]                     # unaligned it would be 7, 7, 2
    for name, v in run_xmodel(blob, feeds).items():
        np.testing.assert_array_equal(v, ref[name])
