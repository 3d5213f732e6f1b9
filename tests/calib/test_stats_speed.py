"""The cheaper statistics pass computes what the plain one did: optimized observer session,
in-place |x| histograms, outputs released per image."""

import numpy as np
import onnx
import pytest

from lsc.calib import qdq
from lsc.calib.observers import AbsHistogram, ChannelMean
from lsc.calib.quantize import QuantConfig, _runner, _statistics, observer_session
from lsc.calib.sources import ArraySource
from tests.calib.nets import dpu_nodes, mixed_net, relu_chain, textured


def _plan(model):
    model = onnx.shape_inference.infer_shapes(model)
    return model, qdq.plan(model, dpu_nodes(model))


@pytest.mark.parametrize("net", [mixed_net, relu_chain])
def test_observer_session_taps_every_tensor_bit_identically(net):
    model, plan = _plan(net())
    names = list(dict.fromkeys(plan.observed + plan.score_layers()))
    feed = {"images": textured(1, 32, seed=5)}
    sess = observer_session(model, names, threads=1)
    assert set(names) <= {o.name for o in sess.get_outputs()}
    got = dict(zip(names, sess.run(names, feed)))
    want = _runner(model, names, 1)(feed)          # optimizations off (lsc.ir.ort default)
    for t in names:
        assert got[t].dtype == want[t].dtype and got[t].shape == want[t].shape, t
        assert np.array_equal(got[t], want[t]), t


def _source(tmp_path, model, n=5):
    p = tmp_path / "cal.npz"
    np.savez(p, images=textured(n, 32, seed=9))
    return ArraySource(p, model)


def test_statistics_equal_the_unoptimized_reference(tmp_path):
    model, plan = _plan(mixed_net())
    src = _source(tmp_path, model)
    cfg = QuantConfig(bins=256, method="random")
    picked = list(range(len(src)))
    before = [f["images"].copy() for _, f in src.iter_feeds(picked)]
    hists, means, scores = _statistics(model, plan, src, picked, cfg)
    assert "images" in hists                          # the input is a quantization point
    assert all(np.array_equal(b, f["images"]) for b, (_, f) in zip(before, src.iter_feeds(picked)))
    convs_out = list(dict.fromkeys(c.qpoint for c in plan.convs))
    run = _runner(model, list(dict.fromkeys(plan.observed + convs_out)), 1)
    ref_h = {t: AbsHistogram(256) for t in plan.observed}
    ref_m = {t: ChannelMean() for t in convs_out}
    for _, feed in src.iter_feeds(picked):
        outs = run(feed)
        for t in plan.observed:
            ref_h[t].update(outs[t])
        for t in convs_out:
            ref_m[t].update(outs[t])
    assert set(hists) == set(ref_h) and set(means) == set(ref_m)
    for t, h in hists.items():
        r = ref_h[t]
        assert (h.exp, h.amax, h.count, h.zeros) == (r.exp, r.amax, r.count, r.zeros), t
        assert np.array_equal(h.counts, r.counts), t
    for t in means:
        assert np.array_equal(means[t], ref_m[t].mean()), t
    assert sorted(scores) == picked and all(s > 0 for s in scores.values())
    again, _, no_scores = _statistics(model, plan, src, picked, QuantConfig(bins=256))
    assert all(np.array_equal(again[t].counts, hists[t].counts) for t in hists)
    assert no_scores == {}             # AVIS scored every candidate in pass 1 already


def test_in_place_update_counts_like_the_copying_one_and_spares_foreign_inputs():
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((2, 4, 8, 8)) * 5).astype(np.float32)
    x[0, 0] = 0.0
    a, b = AbsHistogram(64), AbsHistogram(64)
    a.update(x.copy())
    owned = x.copy()
    b.update(owned, overwrite=True)
    assert (owned >= 0).all() and not np.array_equal(owned, x)   # used as scratch
    assert (a.exp, a.amax, a.count) == (b.exp, b.amax, b.count)
    assert np.array_equal(a.counts, b.counts)
    for foreign in (x.astype(np.float64), x[:, :, ::2], np.asfortranarray(x)):
        keep = foreign.copy()
        c = AbsHistogram(64)
        c.update(foreign, overwrite=True)                   # converted/strided: copied
        assert np.array_equal(foreign, keep)
    ro = x.copy()
    ro.flags.writeable = False
    AbsHistogram(64).update(ro, overwrite=True)
    assert np.array_equal(ro, x)
