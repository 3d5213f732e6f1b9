import numpy as np
import pytest

from lsc.calib import selection
from lsc.calib.quantize import QuantConfig, quantize
from lsc.calib.sources import ArraySource
from lsc.errors import LscInputError
from tests.calib.nets import relu_chain, textured

KEYS = [f"{i:02x}" * 4 for i in (7, 3, 9, 1, 5, 2)]


def test_random_is_seeded_and_order_independent():
    a = selection.select_random(KEYS, 3, seed=1)
    assert a == selection.select_random(KEYS, 3, seed=1)
    perm = [5, 0, 3, 1, 4, 2]
    b = selection.select_random([KEYS[p] for p in perm], 3, seed=1)
    assert {KEYS[perm[i]] for i in b} == {KEYS[i] for i in a}
    assert any(selection.select_random(KEYS, 3, seed=s) != a for s in range(2, 6))


def test_avis_top_k_with_key_tie_break():
    scores = [1.0, 3.0, 3.0, 0.5, 2.0, 3.0]
    ok = [True, True, True, True, True, False]
    got = selection.select_avis(scores, ok, KEYS, 2)
    # indices 1 and 2 tie at 3.0 (5 is excluded); both fit in K=2
    assert got == [1, 2]
    assert selection.select_avis(scores, ok, KEYS, 1) == [1]   # key 0303… < 0909…
    with pytest.raises(LscInputError, match="larger than"):
        selection.select_avis(scores, ok, KEYS, 7)


def test_kcenter_covers_clusters():
    rng = np.random.default_rng(0)
    centers = [np.array([1.0, 1.0]), np.array([100.0, 1.0]), np.array([1.0, 100.0])]
    terms = [c * rng.uniform(0.95, 1.05, 2) for c in centers for _ in range(4)]
    keys = [f"{i:04d}" for i in range(12)]
    scores = [float(t.mean()) for t in terms]
    got = selection.select_kcenter(terms, scores, [True] * 12, keys, 3)
    assert sorted(i // 4 for i in got) == [0, 1, 2]
    assert got == selection.select_kcenter(terms, scores, [True] * 12, keys, 3)


@pytest.mark.parametrize("method", ["random", "kcenter"])
def test_methods_end_to_end(tmp_path, method):
    m = relu_chain(size=16, uneven=False)
    np.save(tmp_path / "a.npy", textured(8, 16))
    res = quantize(m, {n.name for n in m.graph.node}, ArraySource(tmp_path / "a.npy", m),
                   QuantConfig(size=3, method=method, seed=4, bias_correction=False,
                               equalization="off", eval_samples=2))
    cal = res.report_sections["calibration"]
    assert cal["method"] == method and cal["selected_count"] == 3 and cal["seed"] == 4
    assert len(cal["candidates"]) == 8 and sum(c["selected"] for c in cal["candidates"]) == 3


def test_bad_config():
    for kw, msg in [({"method": "x"}, "calib-method"), ({"size": 0}, "positive"),
                    ({"equalization": "maybe"}, "equalization"), ({"fixpos": "x"}, "fix-position")]:
        with pytest.raises(LscInputError, match=msg):
            QuantConfig(**kw).validate()


def test_no_dpu_node_leaves_model_float(tmp_path):
    m = relu_chain(size=16, uneven=False)
    np.save(tmp_path / "a.npy", textured(2, 16))
    res = quantize(m, set(), ArraySource(tmp_path / "a.npy", m), QuantConfig(size=1))
    assert not any(n.op_type == "QuantizeLinear" for n in res.model.graph.node)
    assert res.report_sections["quantization"]["skipped"]
