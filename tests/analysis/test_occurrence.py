"""Occurrence follows the binary: bytes from the memory plan, residency from the cycle model."""

from __future__ import annotations

import json
from math import isclose
from pathlib import Path

import pytest

from lsc.analysis import severity
from lsc.analysis.criticality import (baseline, block_rows, layer_rows, load_inputs,
                                      total_exposure)
from lsc.analysis.model import Span, exposure


def _system(out: Path):
    sm, rec, _ = load_inputs(out)
    base = baseline(sm, rec, severity.load())
    return sm, rec, base, total_exposure(base)


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def test_storage_map_matches_report(tiny_out):
    """Bytes and times of the storage map are the memory plan's and the cycle model's, as
    report.json records them."""
    sm, _, _, _ = _system(tiny_out)
    dpu = _report(tiny_out)["backends"]["dpu"]
    assert sm.total_cycles == dpu["estimated_latency"]["total_cycles"]
    for la in dpu["estimated_latency"]["per_layer"]:
        layer = next(x for x in sm.layers if x.name == la["name"])
        steps = sm.step_cycles[layer.first_instr:layer.first_instr + layer.n_instr]
        assert min(s for s, _ in steps) == la["start_cycle"]
        assert max(e for _, e in steps) == la["end_cycle"]
    regions = {r["name"]: r["size"] for r in dpu["memory"]["regions"]}
    assert sum(p.nbytes for p in sm.pieces if p.region == "INSTR") == regions["INSTR"]
    roots = {t["name"]: t for t in dpu["memory"]["tensors"] if t["name"] == t["root"]}
    for p in sm.pieces:
        if p.region in ("WORK", "IO"):
            h, w, c = roots[p.name]["shape_hwc"]
            assert p.nbytes == h * w * c
    params = sum(p.nbytes for p in sm.pieces if p.region == "PARAM")
    assert params <= dpu["memory"]["param_bytes"] < params + 16 * len(sm.layers) * 2


def test_tensor_occurrence_is_bytes_times_live_time(tiny_out):
    sm, _, base, total = _system(tiny_out)
    clock = sm.clock_mhz * 1e6
    tensors = [p for p in base.pieces if p.span is Span.DPU and p.block.endswith(("workspace", "io"))]
    assert len(tensors) >= 3
    for p in tensors:
        live = (sm.step_cycles[p.hi][1] - sm.step_cycles[p.lo][0]) / clock
        assert live > 0
        assert isclose(exposure(p, base.timeline) / total, p.nbytes * live / total, rel_tol=1e-12)
    # the same factor for every tensor: O / (bytes x live time) = 1 / total exposure
    ratios = {round(exposure(p, base.timeline) / (p.nbytes * (sm.step_cycles[p.hi][1]
              - sm.step_cycles[p.lo][0]) / clock), 9) for p in tensors}
    assert ratios == {1.0}


def test_persistent_pieces_are_held_for_the_frame(tiny_out):
    sm, rec, base, _ = _system(tiny_out)
    host = rec["host_seconds"]
    frame = (sm.total_cycles / (sm.clock_mhz * 1e6) + host["before_accelerator"]
             + host["after_accelerator"] + rec["postprocess"]["reference"]["seconds"])
    assert isclose(base.timeline.frame, frame, rel_tol=1e-12)
    for p in base.pieces:
        if p.block in ("dpu_kernel.param", "dpu_kernel.instr", "opencv"):
            assert p.span is Span.FRAME and isclose(exposure(p, base.timeline), p.nbytes * frame)


def _layer_piece_bytes(base, layer: str, block: str) -> float:
    return sum(p.nbytes for p in base.pieces if p.layer == layer and p.block == block)


def _blocks_of(base, layer: str) -> list[str]:
    return sorted({p.block for p in base.pieces if p.layer == layer})


def test_doubling_a_layers_channels(tiny_out, tiny_out_wide):
    """conv1 with 16 instead of 8 output channels: its weights, bias and output double, so its
    parameter exposure doubles (times the frame's change) and its output's is 2 x bytes x the
    new live time; the kernel's exposure grows by exactly the layers' growth."""
    sm8, _, b8, t8 = _system(tiny_out)
    sm16, _, b16, t16 = _system(tiny_out_wide)
    assert _layer_piece_bytes(b16, "conv1", "dpu_kernel.param") == 2 * _layer_piece_bytes(b8, "conv1", "dpu_kernel.param")
    out8 = next(p for p in b8.pieces if p.layer == "conv1" and p.block == "dpu_kernel.workspace")
    out16 = next(p for p in b16.pieces if p.layer == "conv1" and p.block == "dpu_kernel.workspace")
    assert out16.nbytes == 2 * out8.nbytes == 2 * 16 * 16 * 8

    def e(base, layer, block):
        return sum(exposure(p, base.timeline) for p in base.pieces if p.layer == layer and p.block == block)

    ratio_frame = b16.timeline.frame / b8.timeline.frame
    assert isclose(e(b16, "conv1", "dpu_kernel.param"), 2 * ratio_frame * e(b8, "conv1", "dpu_kernel.param"),
                   rel_tol=1e-12)
    live = lambda sm, p: (sm.step_cycles[p.hi][1] - sm.step_cycles[p.lo][0]) / (sm.clock_mhz * 1e6)  # noqa: E731
    assert isclose(exposure(out16, b16.timeline), 2 * out8.nbytes * live(sm16, out16), rel_tol=1e-12)

    rows8 = {r.key: r for r in layer_rows(b8, t8)}
    rows16 = {r.key: r for r in layer_rows(b16, t16)}
    # the layer's growth: parameters (2 x bytes over the new frame), its output (2 x bytes over
    # the new live time) and what its instructions and bank transfers became in the new binary
    p8 = _layer_piece_bytes(b8, "conv1", "dpu_kernel.param")
    expected = (2 * p8 * b16.timeline.frame - p8 * b8.timeline.frame
                + 2 * out8.nbytes * live(sm16, out16) - out8.nbytes * live(sm8, out8)
                + sum(e(b16, "conv1", blk) - e(b8, "conv1", blk)
                      for blk in ("dpu_kernel.instr", "dpu_kernel.banks")))
    assert isclose(rows16["layer:conv1"].byte_seconds - rows8["layer:conv1"].byte_seconds, expected,
                   rel_tol=1e-9)
    assert set(_blocks_of(b16, "conv1")) == {"dpu_kernel.param", "dpu_kernel.workspace",
                                             "dpu_kernel.instr", "dpu_kernel.banks"}
    k8 = sum(r.byte_seconds for r in block_rows(b8, t8, "top") if r.key == "dpu_kernel")
    k16 = sum(r.byte_seconds for r in block_rows(b16, t16, "top") if r.key == "dpu_kernel")
    shared = lambda b: sum(exposure(p, b.timeline) for p in b.pieces  # noqa: E731
                           if p.block.startswith("dpu_kernel") and p.layer is None)
    grown = sum(rows16[k].byte_seconds - rows8[k].byte_seconds for k in rows8)
    assert isclose(k16 - k8, grown + shared(b16) - shared(b8), rel_tol=1e-9)
    assert k16 > k8
    # and its occurrence share rises with it
    o = lambda rows: rows["layer:conv1"].occurrence  # noqa: E731
    assert o(rows16) > o(rows8)


def test_shares_sum_to_one_and_bands(tiny_out):
    from lsc.analysis.criticality import ordinal

    _, _, base, total = _system(tiny_out)
    rows = block_rows(base, total)
    assert isclose(sum(r.occurrence for r in rows), 1.0, rel_tol=1e-12)
    assert [ordinal(x) for x in (0.0, 1e-4, 1e-3, 0.05, 0.1, 1.0)] == [0, 1, 2, 3, 4, 4]


def test_no_storage_model_is_bad_input(tmp_path):
    from lsc.errors import LscInputError

    with pytest.raises(LscInputError, match="report.json"):
        load_inputs(tmp_path)
