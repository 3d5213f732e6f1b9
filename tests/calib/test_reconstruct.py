"""Layer-wise reconstruction of the weight rounding (lsc.calib.reconstruct): it lowers the
held-out INT8 error, every weight stays an int8 at its layer's power-of-two position, the
selective update keeps nearest rounding where it declines, and it is deterministic."""

import json

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from lsc.calib import fixpos, qdq
from lsc.calib import reconstruct as rc
from lsc.calib.quantize import QuantConfig, _runner, _with_node_keys, quantize
from lsc.calib.sources import ArraySource
from lsc.compiler.config import CompileOptions
from lsc.ir.blas import openblas
from lsc.errors import LscInputError
from tests.calib.nets import dpu_nodes, mixed_net, textured
from tests.calib.test_bias_eq import _held_out_error

ITERS = 80


def _quant(m, path, seed=0, equalization_mode="off", **kw):
    cfg = QuantConfig(size=16, method="random", seed=seed, eval_samples=4,
                      equalization=equalization_mode, bias_correction=False, threads=1,
                      reconstruct_iters=ITERS, **kw)
    return quantize(m, dpu_nodes(m), ArraySource(path, m), cfg)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    m = mixed_net()
    p = tmp_path_factory.mktemp("rc") / "cal.npz"
    np.savez(p, images=textured(24, seed=0))
    return m, p, _quant(m, p, reconstruct=False), _quant(m, p, reconstruct=True)


def _int8_weights(qmodel):
    """{conv node: (int8 weights, position)} read back from the QDQ model."""
    inits = {t.name: numpy_helper.to_array(t) for t in qmodel.graph.initializer}
    prod = {o: n for n in qmodel.graph.node for o in n.output}
    out = {}
    for n in qmodel.graph.node:
        if n.op_type == "Conv":
            dq = prod[n.input[1]]
            w, s = inits[dq.input[0]], float(inits[dq.input[1]])
            out[n.name] = (w, int(round(-np.log2(s))))
    return out


def test_reconstruction_lowers_held_out_error(runs):
    m, _, off, on = runs
    held = textured(16, seed=7)
    e_off, e_on = _held_out_error(m, off.model, held), _held_out_error(m, on.model, held)
    sec = on.report_sections["quantization"]["reconstruction"]
    print(f"\nmixed_net held-out rel-L2: nearest {e_off:.5f}, reconstructed {e_on:.5f}; "
          f"kept {sec['kept']}, declined {sec['declined']}")
    assert e_on < 0.98 * e_off
    assert sec["kept"] >= 1 and sec["error_after"] <= sec["error_before"]
    assert "reconstruction" not in off.report_sections["quantization"]


def test_weights_stay_int8_at_their_position_and_declined_layers_keep_nearest(runs):
    m, _, off, on = runs
    sec = on.report_sections["quantization"]["reconstruction"]
    got, ref = _int8_weights(on.model), _int8_weights(off.model)
    finits = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    changed = 0
    for node, rec in sec["layers"].items():
        (q, p), (q0, p0) = got[node], ref[node]
        assert q.dtype == np.int8 and p == p0          # same position as without it
        w = finits[f"{node}.w"]
        assert np.array_equal(q0, fixpos.quantize_weight(w, p))
        if rec["kept"]:
            # only up/down choices: every integer is floor or floor + 1 of W·2^p
            f = np.floor(w.astype(np.float64) * 2.0 ** p)
            assert np.all((q == np.clip(f, -128, 127)) | (q == np.clip(f + 1, -128, 127)))
            changed += int(np.count_nonzero(q != q0))
        else:
            assert np.array_equal(q, q0), node
    assert changed > 0


def _setup():
    """(float model with node keys, plan, positions, 16 calibration feeds) of mixed_net."""
    from lsc.calib.observers import AbsHistogram

    m = _with_node_keys(mixed_net())
    x = textured(16, seed=0)
    plan = qdq.plan(m, dpu_nodes(m))
    hists = {t: AbsHistogram(2048) for t in plan.observed}
    run = _runner(m, plan.observed, 1)
    feeds = [{"images": x[i:i + 1]} for i in range(len(x))]
    for f in feeds:
        for t, v in run(f).items():
            hists[t].update(v)
    return m, plan, qdq.resolve_positions(plan, m, hists, "minmse"), feeds


def _reconstruct(m, plan, pos, feeds, score=None, **kw):
    return rc.reconstruct(m, plan, pos, lambda fm: qdq.build(fm, plan, pos),
                          lambda: iter(feeds), lambda mm, names: _runner(mm, names, 1),
                          score, rc.ReconConfig(iters=ITERS, **kw))


def test_written_weights_quantize_back_exactly(tmp_path):
    """The float model handed to qdq.build holds W' = q·2^-p, and qdq.build's quantize of
    W' returns exactly q (so the QDQ model and the DPU binary get the learned integers)."""
    m, plan, pos, feeds = _setup()
    out, sec = _reconstruct(m, plan, pos, feeds)
    inits = {t.name: numpy_helper.to_array(t) for t in out.graph.initializer}
    qm, _ = qdq.build(out, plan, pos)
    qw = _int8_weights(qm)
    kept = [c for c in plan.convs if sec["layers"][c.node]["kept"]]
    assert kept and sec["selective"] is None
    for c in kept:
        w, p = inits[c.weight], pos.weight[c.node]
        q = fixpos.quantize_weight(w, p)
        assert np.array_equal(w, (q.astype(np.float64) * 2.0 ** -p).astype(np.float32))
        assert np.array_equal(qw[c.node][0], q)


def test_same_inputs_and_seed_give_byte_identical_model(runs):
    m, p, _, on = runs
    again = _quant(m, p, reconstruct=True)
    assert again.model.SerializeToString() == on.model.SerializeToString()
    a = json.dumps(on.report_sections["quantization"]["reconstruction"]["layers"], sort_keys=True)
    b = json.dumps(again.report_sections["quantization"]["reconstruction"]["layers"],
                   sort_keys=True)
    assert a == b


def test_bad_iteration_count_is_an_input_error():
    with pytest.raises(LscInputError, match="--reconstruct-iters"):
        QuantConfig(reconstruct=True, reconstruct_iters=0).validate()
    with pytest.raises(LscInputError, match="--reconstruct-iters"):
        CompileOptions(model=__import__("pathlib").Path("m.onnx"), reconstruct_iters=-1).validate()


def test_unsupported_layers_are_skipped_with_a_reason():
    m = onnx.ModelProto()
    m.CopyFrom(mixed_net())
    spec = qdq.ConvSpec("n", "ConvTranspose", "x", "y", "y", "w", None)
    assert "ConvTranspose" in rc._skip_reason(spec, m.graph.node[0], {}, {})


def test_equalization_auto_reconstructs_only_the_chosen_candidate(tmp_path):
    """auto decides on the candidates without reconstruction, then reconstructs the chosen
    one: on a net where equalization wins, the result is exactly ``equalization on``."""
    from tests.calib.nets import relu_chain

    m = relu_chain(uneven=True)
    p = tmp_path / "cal.npz"
    np.savez(p, images=textured(24, seed=0))
    auto = _quant(m, p, reconstruct=True, equalization_mode="auto")
    on = _quant(m, p, reconstruct=True, equalization_mode="on")
    q = auto.report_sections["quantization"]
    assert q["equalization"]["applied"] and "reconstruction" in q
    assert auto.model.SerializeToString() == on.model.SerializeToString()


def test_cli_reconstruct_reaches_report_and_dpu_binary(tmp_path):
    """`lsc compile --reconstruct`: the section is in report.json and the DPU binary computes
    exactly what quantized.onnx (with the learned integers) computes in ORT."""
    from click.testing import CliRunner

    from lsc.backends import registry
    from lsc.cli import cli

    onnx.save(mixed_net(), tmp_path / "m.onnx")
    np.savez(tmp_path / "cal.npz", images=textured(24, seed=0))
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["compile", str(tmp_path / "m.onnx"), "-o", str(out), "--calib",
                                 str(tmp_path / "cal.npz"), "--calib-size", "8", "--reconstruct",
                                 "--reconstruct-iters", "20"])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    assert rep["options"]["reconstruct"] and rep["options"]["reconstruct_iters"] == 20
    sec = rep["quantization"]["reconstruction"]
    assert sec["kept"] >= 1 and all(v.get("iterations", 20) == 20 for v in sec["layers"].values())
    feed = {"images": textured(1, seed=11)}
    dpu = registry.get("dpu").load(out / "model.xmodel").run(feed)
    ort = registry.get("ort").load(out / "quantized.onnx").run(feed)
    for k in ort:
        np.testing.assert_array_equal(dpu[k], ort[k])
    from lsc.cli import main

    assert main(["compile", str(tmp_path / "m.onnx"), "-o", str(tmp_path / "o2"),
                 "--reconstruct-iters", "0"]) == 2
    assert not (tmp_path / "o2").exists()


def test_stage_frontier_gives_the_full_forward_inputs():
    """Each stage's inputs come from its frontier (computed from the previous stage's) and
    a cut sub-model: bit-identical to the full QDQ model's forward."""
    m, plan, pos, feeds = _setup()
    qm, _ = qdq.build(m, plan, pos)
    qnodes = {n.name: n for n in qm.graph.node}
    run = rc._Run(m, pos, lambda fm: qdq.build(fm, plan, pos), lambda: iter(feeds),
                  lambda mm, names: _runner(mm, names, 1), None, rc.ReconConfig())
    stages = rc._stages(m, [c for c in plan.convs if c.op_type == "Conv"], 3)
    assert len(stages) == 3
    for stage in stages:
        convs = [c for level in stage for c in level]
        run.frontier(convs)
        names, cache = run.front
        taps = list(dict.fromkeys(qnodes[c.node].input[0] for c in convs))
        todo = [t for t in taps if t not in cache[0]]
        sub = rc._cut(qm, names, todo, cache[0]) if todo else None
        assert sub is None or len(sub.graph.node) < len(qm.graph.node)
        full = _runner(qm, taps, 1)
        for n, feed in enumerate(feeds):
            want = full(feed)
            got = (dict(_runner(sub, todo, 1)({i.name: cache[n][i.name] for i in sub.graph.input}))
                   if todo else {})
            got.update({t: cache[n][t] for t in taps if t not in got})
            for t in taps:
                np.testing.assert_array_equal(got[t], want[t])


def test_a_stage_whose_end_to_end_error_rises_keeps_nearest_rounding():
    m, plan, pos, feeds = _setup()
    calls = []

    def score(_fm):                       # the first call is the baseline, then it rises
        calls.append(1)
        return 1.0 if len(calls) == 1 else 2.0
    out, sec = _reconstruct(m, plan, pos, feeds, score=score, stages=2)
    learned = [r for r in sec["layers"].values() if "local_rel_mse_after" in r
               and r.get("reason") != "no local gain"]
    assert learned and sec["kept"] == 0 and sec["error_after"] == 1.0
    assert all(r["reason"] == "end-to-end error rose" and r["error_after"] == 2.0
               for r in learned)
    assert sec["end_to_end_checks"] == len(calls) <= 1 + sec["stages"]
    a = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    for t in out.graph.initializer:
        assert np.array_equal(numpy_helper.to_array(t), a[t.name]), t.name


def test_gradient_steps_run_on_one_blas_thread_and_restore_it(monkeypatch):
    blas = openblas()
    if blas is None:
        pytest.skip("numpy's BLAS is not an OpenBLAS found in /proc/self/maps")
    get, put = blas
    before = int(get())
    m, plan, pos, feeds = _setup()
    seen = []
    orig = rc._adaround

    def spy(*a, **kw):
        seen.append(int(get()))
        return orig(*a, **kw)
    monkeypatch.setattr(rc, "_adaround", spy)
    _, sec = _reconstruct(m, plan, pos, feeds)
    assert sec["blas_threads"] == 1 and seen and set(seen) == {1}
    assert int(get()) == before
