"""Each mitigation scenario's memory and time overheads follow from the memory plan and the
cycle model (and, for static-only allocation, from the measured post-processors)."""

from __future__ import annotations

import json
from math import isclose

from lsc.analysis import mitigations, severity
from lsc.analysis.criticality import baseline, footprint_bytes, global_c, layer_rows, load_inputs, total_exposure
from lsc.analysis.model import exposure
from lsc.analysis.report import analyze


def _ctx(out, sev_path=None):
    sm, rec, _ = load_inputs(out)
    table = severity.load(sev_path)
    base = baseline(sm, rec, table)
    return base, mitigations.Context(sm, rec, table, total_exposure(base))


def test_static_only_allocation(tiny_out):
    base, ctx = _ctx(tiny_out)
    st = mitigations.static_only(base, ctx)
    pp = ctx.measurement["postprocess"]
    assert isclose(footprint_bytes(st) - footprint_bytes(base),
                   pp["lsc"]["static_bytes"] + pp["lsc"]["dynamic_peak_bytes"]
                   - pp["reference"]["dynamic_peak_bytes"])
    assert isclose(st.timeline.frame - base.timeline.frame, pp["lsc"]["seconds"] - pp["reference"]["seconds"])
    dyn = lambda sc: sum(exposure(p, sc.timeline) for p in sc.pieces  # noqa: E731
                         if p.block == "postproc" and p.allocation == "dynamic")
    assert isclose(dyn(base), 24 * (1 << 20) * 0.05) and isclose(dyn(st), 4096 * 0.025)
    assert st.postprocessor == "lsc"


def test_tmr_overheads_follow_plan_and_cycle_model(tiny_out, tmp_path):
    f = tmp_path / "sev.toml"
    f.write_text("[mitigations.tmr]\nlayers = 1\n")
    base, ctx = _ctx(tiny_out, f)
    top = layer_rows(base, ctx.total)[0].key.split(":", 1)[1]
    tmr = mitigations.selective_tmr(base, ctx)
    sm = ctx.storage
    la = next(x for x in sm.layers if x.name == top)
    steps = sm.step_cycles[la.first_instr:la.first_instr + la.n_instr]
    span = max(e for _, e in steps) - min(s for s, _ in steps)
    assert isclose(tmr.timeline.frame - base.timeline.frame, 2 * span / (sm.clock_mhz * 1e6), rel_tol=1e-12)
    dpu = json.loads((tiny_out / "report.json").read_text())["backends"]["dpu"]
    out = next(t for t in dpu["memory"]["tensors"]
               if t["name"] == next(p.name for p in base.pieces if p.layer == top and p.block.endswith("workspace")))
    h, w, c = out["shape_hwc"]
    own = (la.n_instr * 32 + sum(p.nbytes for p in base.pieces if p.layer == top and p.block == "dpu_kernel.param"))
    added = 2 * (own + h * w * c)                     # two more copies of code, weights, output
    assert tmr.detail["layers"] == [{"layer": top, "cycles": span, "added_cycles": 2 * span,
                                     "added_bytes": added}]
    # held at once: the persistent copies always, the output replicas where they are live
    grown = footprint_bytes(tmr) - footprint_bytes(base)
    assert 2 * own <= grown <= added
    replicated = [p for p in tmr.pieces if p.layer == top and p.severity.source == "mitigation"]
    assert replicated and all(p.severity.value == 1 for p in replicated)


def test_edac_overheads(tiny_out):
    base, ctx = _ctx(tiny_out)
    ed = mitigations.edac_scrubbing(base, ctx)
    dpu = json.loads((tiny_out / "report.json").read_text())["backends"]["dpu"]
    instr = next(r["size"] for r in dpu["memory"]["regions"] if r["name"] == "INSTR")
    params = sum(p.nbytes for p in base.pieces if p.block == "dpu_kernel.param")
    assert isclose(footprint_bytes(ed) - footprint_bytes(base), 0.125 * (instr + params))
    sm = ctx.storage
    scrub = 1.125 * (instr + params) / sm.ddr_bytes_per_cycle / (sm.clock_mhz * 1e6)
    assert isclose(ed.timeline.scrub, scrub, rel_tol=1e-12)
    assert isclose(ed.timeline.frame - base.timeline.frame, scrub, rel_tol=1e-6)
    assert global_c(ed, ctx.total) < global_c(base, ctx.total)


def test_cumulative_table(tiny_out):
    rep = analyze(tiny_out)
    stages = rep["mitigations"]
    assert [s["stage"] for s in stages] == ["unmitigated", "static", "tmr", "edac"]
    for prev, s in zip(stages, stages[1:]):
        assert isclose(s["delta_pct"], 100 * (s["global_C"] - prev["global_C"]) / prev["global_C"], abs_tol=1e-3)
    assert isclose(stages[-1]["cumulative_pct"],
                   100 * (stages[-1]["global_C"] - stages[0]["global_C"]) / stages[0]["global_C"], abs_tol=1e-3)
    only = analyze(tiny_out, mitigation_list="edac")
    assert [s["stage"] for s in only["mitigations"]] == ["unmitigated", "edac"]
