"""Host storage classes (HOST_IN, HOST_OUT, POST): the staged post-processing, flips before a
buffer's write are masked, corrupted top detections are critical, NaN is judged, exposure
is bytes × bits × live seconds, 1 and 2 workers agree, the report lists the classes.

The fixture is a tiny YOLOv8-seg-shaped head (32² input, 16 anchors, 2 classes, 4 masks)
whose decode tail (Reshape, Sigmoid, Mul) runs on the CPU: every host stage exists."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.analysis import footprint
from lsc.inject.campaign import Config, open_target, prepare, run
from lsc.inject.engine import load_engine
from lsc.inject.faults import Fault
from lsc.inject.host import HOST_STORAGES, STAGE_RECORD
from lsc.inject.outcome import Outcome
from lsc.inject.report import format_text, measured_severity, summarize
from test_inject_campaign import _rows
from inject_fixtures import compile_model_to

NC, NM = 2, 4
HOST = ("HOST_IN", "HOST_OUT", "POST")
RECORD = {"before_accelerator": 0.001, "after_accelerator": 0.002, "post": 0.003}


def tiny_seg_model(seed: int = 0) -> onnx.ModelProto:
    """images (1,3,32,32) → Conv s4 → Relu → {Conv 1x1 → output1 (1,4,8,8); Conv s2 →
    Reshape (1,10,16) → Sigmoid → × (32,32,16,16,1..) → output0}."""
    rng = np.random.default_rng(seed)
    ch = 4 + NC + NM
    inits = {"w1": rng.normal(0, 0.3, (8, 3, 3, 3)), "b1": rng.normal(0, 0.1, 8),
             "wp": rng.normal(0, 0.5, (NM, 8, 1, 1)), "wd": rng.normal(0, 0.3, (ch, 8, 3, 3)),
             "bd": rng.normal(0, 0.3, ch),
             "scale": np.array([32, 32, 16, 16] + [1] * (NC + NM)).reshape(1, ch, 1)}
    arrays = [numpy_helper.from_array(np.asarray(a, np.float32), n) for n, a in inits.items()]
    arrays.append(numpy_helper.from_array(np.array([1, ch, 16], np.int64), "shape"))
    nodes = [helper.make_node("Conv", ["images", "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1],
                              strides=[4, 4]),
             helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
             helper.make_node("Conv", ["r1", "wp"], ["output1"], name="proto"),
             helper.make_node("Conv", ["r1", "wd", "bd"], ["d"], name="det", pads=[1, 1, 1, 1], strides=[2, 2]),
             helper.make_node("Reshape", ["d", "shape"], ["d3"], name="flat"),
             helper.make_node("Sigmoid", ["d3"], ["s3"], name="sig"),
             helper.make_node("Mul", ["s3", "scale"], ["output0"], name="scale_boxes")]
    graph = helper.make_graph(
        nodes, "tiny_seg", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 32, 32])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, ch, 16]),
         helper.make_tensor_value_info("output1", TensorProto.FLOAT, [1, NM, 8, 8])], arrays)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def _record(out: Path) -> None:
    """A fixed footprint record (what lsc criticality measures) so the test measures nothing there."""
    sha = hashlib.sha256((out / "model.xmodel").read_bytes()).hexdigest()
    rec = {"version": footprint.RECORD_VERSION, "artifact": "model.xmodel", "artifact_sha256": sha,
           "measured_on": {"machine": "test", "python": "3.11", "frames": 3},
           "static_bytes": {"backbone": 0, "opencv": 0, "math": 0, "dpu_runtime": 0}, "libraries": {},
           "emulation_bytes": 0,
           "host_seconds": {k: RECORD[k] for k in ("before_accelerator", "after_accelerator")},
           "postprocess": {"lsc": {"static_bytes": 0, "dynamic_peak_bytes": 0, "seconds": RECORD["post"],
                                   "split": {}}}}
    (out / footprint.RECORD_NAME).write_text(json.dumps(rec, sort_keys=True))


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    out = compile_model_to(tmp_path_factory.mktemp("inj_host"), "seg", tiny_seg_model())
    _record(out)
    return out


@pytest.fixture(scope="module")
def engine(out_dir):
    e = load_engine(out_dir, Config(frames=1))
    e.golden(0)
    return e


def _fault(engine, name: str, byte: int, bit: int, stage: str, width: int = 1) -> Fault:
    host = engine._host
    host.golden(0)
    buf = next(b for b in host._plan.buffers if b.name == name)
    return Fault(0, 0, 0, 0, buf.storage, buf.offset + byte, bit, width, host._plan.stages.index(stage), name)


def _outcome(engine, fault: Fault):
    r = engine.run(fault)
    assert not r.reason.startswith("host pipeline raised"), r.reason
    return r.outcome, r.reason


def test_every_host_stage_and_a_detection_exist(engine):
    g = engine._host.golden(0)
    assert engine._host._plan.stages == ("quantize", "dequantize", "cpu:1", "rank", "decode", "nms", "gather",
                                         "masks")
    assert len(g.detections) >= 3


def test_staged_post_processing_equals_the_post_processor(engine):
    g = engine._host.golden(0)
    post = engine._host._post
    o0, o1 = g.outputs.values()
    want = post(o0, o1).copy()
    got = post(o0, o1, at=lambda j: None).copy()
    for a, b in zip((want.boxes, want.scores, want.classes, want.masks), (got.boxes, got.scores, got.classes,
                                                                         got.masks)):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("name, stage", [("post._boxes", "gather"), ("post._scores", "gather"),
                                         ("post._cand", "decode"), ("post._conf", "rank"),
                                         ("d_dq", "dequantize"), ("output0", "cpu:1")])
def test_a_flip_before_the_buffer_is_written_is_masked(engine, name, stage):
    buf = next(b for b in engine._host._plan.buffers if b.name == name)
    assert engine._host._plan.stages.index(stage) < buf.first       # never sampled there
    for byte in range(0, min(buf.nbytes, 64), 3):
        assert _outcome(engine, _fault(engine, name, byte, 6, stage))[0] is Outcome.MASKED


def test_sign_flip_in_the_top_score_or_box_is_a_critical_sdc(engine):
    g = engine._host.golden(0)
    top = int(np.argmax(g.detections.scores))
    # float32 little-endian: byte 3 bit 7 is the sign; box row 0..3 = x1 y1 x2 y2
    assert _outcome(engine, _fault(engine, "post._scores", 4 * top + 3, 7, "masks")) == \
        (Outcome.CRITICAL, "false negative")
    assert _outcome(engine, _fault(engine, "post._boxes", 16 * top + 8 + 3, 7, "masks"))[0] is Outcome.CRITICAL
    # its exponent's top bit flipped up (0.64 → 0.64·2^128) keeps the detection: tolerable;
    # the next one down (0.64 → 0.64·2^-64) drops it below the threshold: critical
    assert _outcome(engine, _fault(engine, "post._scores", 4 * top + 3, 6, "masks"))[0] is Outcome.TOLERABLE
    assert _outcome(engine, _fault(engine, "post._scores", 4 * top + 3, 5, "masks")) == \
        (Outcome.CRITICAL, "false negative")


def test_low_mantissa_input_flip_is_masked_before_any_dpu_run(engine):
    r = engine.run(_fault(engine, "images", 4 * 100, 0, "quantize"))
    assert (r.outcome, r.reason, r.steps) == (Outcome.MASKED, "quantized input unchanged", 0)
    r = engine.run(_fault(engine, "images", 4 * 100 + 3, 6, "quantize"))     # exponent: saturates
    assert r.steps > 0 and r.outcome is not Outcome.DUE


def test_nan_and_inf_from_float_flips_are_judged_not_crashed(engine):
    """Every exponent bit of every output0 value, flipped as the post-processing starts: NaN or
    Inf in a score the threshold drops changes nothing; no flip makes the pipeline raise."""
    seen = set()
    for byte in range(2, 640, 4):
        for bit in ([7] if byte % 4 == 2 else range(7)):
            seen.add(_outcome(engine, _fault(engine, "output0", byte, bit, "rank"))[0])
    assert Outcome.MASKED in seen and Outcome.CRITICAL in seen


def test_host_exposure_is_bytes_times_bits_times_live_seconds(out_dir):
    _, u, _ = open_target(out_dir, Config())
    host = u.host
    secs = host.seconds
    by_phase = {p: float(secs[[j for j, q in enumerate(host.plan.phases) if q == p]].sum())
                for p in ("before", "after", "post")}
    assert by_phase == pytest.approx({"before": RECORD["before_accelerator"], "after": RECORD["after_accelerator"],
                                      "post": RECORD["post"]})
    assert (out_dir / STAGE_RECORD).is_file()
    for s in HOST:
        want = sum(b.nbytes * 8 * (host.frame_seconds if b.persistent else secs[b.first:b.last + 1].sum())
                   for b in host.plan.buffers if b.storage == s and b.first <= b.last)
        assert want > 0 and u.live_exposure(s) == pytest.approx(want)
        assert u.total_exposure(s) == pytest.approx(u.storages[s] * 8 * (secs.sum() + u.frame_seconds))




CONFIG = Config(n=6, frames=2, snapshots=4, storages=("PARAM",) + HOST)


@pytest.fixture(scope="module")
def campaign(out_dir, tmp_path_factory):
    db = tmp_path_factory.mktemp("inj_host_db") / "one.db"
    run(prepare(out_dir, db, CONFIG, resume=False), 1)
    return db


def test_one_and_two_workers_give_the_same_rows_with_host_faults(out_dir, campaign, tmp_path):
    one = _rows(campaign)
    assert {r[4] for r in one["faults"]} == {"PARAM", *HOST}
    assert not any(r[11].startswith("host pipeline raised") for r in one["faults"])
    run(prepare(out_dir, tmp_path / "two.db", CONFIG, resume=False), 2)
    assert _rows(tmp_path / "two.db") == one


def test_report_and_measured_severity_list_the_host_classes(campaign):
    s = summarize(campaign)
    assert [r["storage"] for r in s["storages"] if r["storage"] in HOST_STORAGES] == sorted(HOST)
    assert sum(r["critical_share"] for r in s["storages"]) == pytest.approx(1.0) or \
        all(r["critical_share"] == 0 for r in s["storages"])
    text = format_text(s)
    assert all(h in text for h in HOST) and "host frame" in text
    m = measured_severity(s, str(campaign))
    assert {"dpu_runtime", "postproc", "dpu_kernel.param"} <= set(m.blocks)
    host_names = {r["layer"] for r in s["layers"] if r["host"]}
    assert host_names and not host_names & set(m.layers)
