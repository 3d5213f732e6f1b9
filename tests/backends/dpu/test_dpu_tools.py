"""Cycle model, lsc diff / inspect / run library functions, input loading."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

from dpu_models import all_ops_model, mid_fallback_model
from lsc.backends.dpu import hazards, isa
from lsc.backends.dpu.arch import Arch
from lsc.backends.dpu.backend import XmodelCompiler, run_xmodel
from lsc.backends.dpu.cycle_model import estimate, instr_cost
from lsc.data.feeds import load_inputs
from lsc.backends.dpu.inspect import inspect_json, inspect_xmodel
from lsc.compiler import report as report_io
from lsc.compiler.diff import diff_out_dir as diff_backends
from lsc.errors import LscInputError


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("out")
    _, q, feeds = all_ops_model(act="Relu", size=16)
    blob, rep = XmodelCompiler().compile(q, cfg={"rounding": "even"})
    onnx.save(q, str(d / "quantized.onnx"))
    (d / "model.xmodel").write_bytes(blob)
    np.save(d / "x.npy", feeds["x"])
    (d / report_io.REPORT_NAME).write_text(report_io.dumps(
        {"schema_version": report_io.SCHEMA_VERSION, "backend": "dpu"}))
    return d, rep


def test_conv_cycles_follow_the_parallelism_formula():
    """PP pixels of one output row x ICP x OCP per cycle: ceil(OW/PP)·OH·ceil(IC/ICP)·ceil(OC/OCP)·KH·KW
    (docs/isa.md "Cycle model"; the schedule itself: test_dpu_schedule.py)."""
    arch = Arch()
    conv = isa.make("CONV", kh=3, kw=3, in_h=10, in_w=20, in_c=20, out_c=40, out_h=10, out_w=20,
                    stride_h=1, stride_w=1, pad_t=1, pad_b=1, pad_l=1, pad_r=1)
    c, d, macs = instr_cost(conv, arch, 20.0)
    assert c == 3 * 10 * 2 * 3 * 9 and d == 0 and macs == 200 * 9 * 20 * 40
    load = isa.make("LOAD", count=4, length=100, ddr_stride=100, bank_stride=100, bank_addr=8000)
    assert instr_cost(load, arch, 20.0) == (0, 23, 0)        # 400 contiguous bytes = 7 bursts of 64 B
    prog = [conv, load, isa.make("END")]
    hazards.assign_tokens(prog)
    est = estimate(prog, {0: "conv"}, arch, clock_mhz=100.0, ddr_gbps=2.0)
    e = est.per_layer[0]
    ov = arch.instr_overhead_cycles
    assert e["compute_cycles"] == c + ov and e["ddr_cycles"] == 448 // 20 + 1 + ov
    assert e["cycles"] == est.total_cycles == e["compute_cycles"]   # disjoint bytes: the LOAD runs beside it
    assert est.total_ms == pytest.approx(est.total_cycles / 100e3)
    assert 0 < e["utilization"] <= 1


def test_report_carries_latency_and_memory(out_dir):
    _, rep = out_dir
    est = rep["estimated_latency"]
    assert est["clock_mhz"] == 300.0 and est["latency_ms"] > 0
    assert sum(la["cycles"] for la in est["per_layer"]) == est["total_cycles"]
    assert rep["memory"]["peak_workspace_bytes"] < rep["memory"]["sum_activation_bytes"]
    json.dumps(rep)


def test_diff_backends_on_out_dir(out_dir):
    d, _ = out_dir
    r = diff_backends(d, inputs=d / "x.npy", n=1, per_layer=True)
    assert r.bit_exact and r.first_divergence is None
    assert "bit-exact" in r.format()
    j = r.to_json()
    assert j["n_inputs"] == 1 and j["layers"] and all(la["max_lsb"] == 0 for la in j["layers"])
    r2 = diff_backends(d, n=2)                            # seeded synthetic inputs
    assert r2.n_inputs == 2 and not r2.layers


def test_diff_backends_errors(tmp_path, out_dir):
    with pytest.raises(LscInputError, match="holds no report.json"):
        diff_backends(tmp_path)
    with pytest.raises(LscInputError, match="optimized.onnx not found"):
        diff_backends(out_dir[0], against="fp32")
    with pytest.raises(LscInputError, match="compared with itself"):
        diff_backends(out_dir[0], against="dpu")


def test_inspect_lists_everything(out_dir):
    d, rep = out_dir
    text = inspect_xmodel(d / "model.xmodel", asm=True)
    for word in ("sections:", "META", "CPU_ONNX", "subgraphs", "memory map", "WORK", "instructions:", "CONV",
                 "disassembly:", "estimated latency"):
        assert word in text
    j = inspect_json(d / "model.xmodel")
    assert len(j["instructions"]) == rep["instruction_count"]
    assert j["instruction_counts"] == rep["instructions_by_op"]


def test_run_xmodel_from_path_and_errors(out_dir, tmp_path):
    d, _ = out_dir
    x = np.load(d / "x.npy")
    out = run_xmodel(d / "model.xmodel", {"x": x})
    assert out["out"].shape == (1, 4, 14, 14)
    with pytest.raises(LscInputError, match="cannot read"):
        run_xmodel(tmp_path / "missing.xmodel", {"x": x})
    bad = tmp_path / "bad.xmodel"
    bad.write_bytes(b"not an xmodel at all, just text......")
    with pytest.raises(LscInputError, match="bad magic"):
        run_xmodel(bad, {"x": x})


def test_load_inputs_formats(tmp_path):
    import cv2
    specs = [{"name": "x", "shape": [1, 3, 8, 8], "dtype": 1}]
    img = np.zeros((24, 24, 3), np.uint8)  # square: the letterbox adds no padding
    img[..., 2] = 255                                        # red in BGR
    cv2.imwrite(str(tmp_path / "a.png"), img)
    (f,) = load_inputs(tmp_path / "a.png", specs)
    assert f["x"].shape == (1, 3, 8, 8) and f["x"][0, 0].min() == 1.0 and f["x"][0, 2].max() == 0.0
    np.save(tmp_path / "b.npy", np.ones((2, 1, 3, 8, 8), np.float32))
    assert len(load_inputs(tmp_path / "b.npy", specs)) == 2
    np.savez(tmp_path / "c.npz", x=np.ones((1, 3, 8, 8), np.float32))
    assert load_inputs(tmp_path / "c.npz", specs)[0]["x"].sum() == 192
    assert len(load_inputs(tmp_path, specs, n=3)) == 3
    a, b = load_inputs(None, specs, n=2, seed=3), load_inputs(None, specs, n=2, seed=3)
    np.testing.assert_array_equal(a[1]["x"], b[1]["x"])
    np.save(tmp_path / "bad.npy", np.ones((3, 3), np.float32))
    with pytest.raises(LscInputError, match="needs"):
        load_inputs(tmp_path / "bad.npy", specs)


def test_report_lists_cpu_fallback_subgraphs():
    _, q, _ = mid_fallback_model()
    _, rep = XmodelCompiler().compile(q)
    assert [s["device"] for s in rep["subgraphs"]].count("CPU") == 1
    with pytest.raises(LscInputError, match="rounding"):
        XmodelCompiler().compile(q, cfg={"rounding": "up"})
