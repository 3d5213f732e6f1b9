"""The fast engine (dataflow-aware resumption, the snapshot path) gives every fault the naive
full re-run's outcome, and every SDC its outputs bit for bit: on a seeded sample across every
storage class, unmitigated and under each mitigation; campaigns stay deterministic with 1 and
2 workers."""

from __future__ import annotations

import random
import sqlite3
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lsc.backends.base import Flip
from lsc.inject import db as campaign_db
from lsc.inject import mitigations as M
from lsc.inject.campaign import Config, Mitigated, calibration_frames, open_target, prepare, run, sha256_of
from lsc.inject.engine import Engine
from lsc.inject.faults import build_strata, campaign_key, plan
from tests.analysis.conftest import write_record
from inject_fixtures import compile_model_to

N = 5                          # faults per storage class


def branched_model(seed: int = 0) -> onnx.ModelProto:
    """images (1,3,16,16) → conv a → relu → two branches (conv b1, conv b2) → concat → conv c
    ("out"), and conv d of b2 alone ("side"): parallel layers, a concat, two outputs."""
    rng = np.random.default_rng(seed)
    w = {"wa": (8, 3, 3, 3), "wb1": (4, 8, 3, 3), "wb2": (4, 8, 1, 1), "wc": (4, 8, 1, 1), "wd": (2, 4, 3, 3)}
    inits = [numpy_helper.from_array(rng.normal(0, 0.3, s).astype(np.float32), n) for n, s in w.items()]
    inits += [numpy_helper.from_array(rng.normal(0, 0.1, s[0]).astype(np.float32), "b" + n[1:]) for n, s in w.items()]
    conv = lambda x, n, y, k: helper.make_node("Conv", [x, "w" + n, "b" + n], [y], name=f"conv_{n}",  # noqa: E731
                                                pads=[k // 2] * 4)
    nodes = [conv("images", "a", "ca", 3), helper.make_node("Relu", ["ca"], ["ra"], name="relu_a"),
             conv("ra", "b1", "cb1", 3), conv("ra", "b2", "cb2", 1),
             helper.make_node("Relu", ["cb1"], ["rb1"], name="relu_b1"),
             helper.make_node("Concat", ["rb1", "cb2"], ["cat"], name="cat", axis=1),
             conv("cat", "c", "out", 1), conv("cb2", "d", "side", 3)]
    graph = helper.make_graph(
        nodes, "branched", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 16, 16])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4, 16, 16]),
         helper.make_tensor_value_info("side", TensorProto.FLOAT, [1, 2, 16, 16])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory) -> Path:
    out = compile_model_to(tmp_path_factory.mktemp("fast_path"), "branched", branched_model())
    write_record(out)
    return out


@pytest.fixture(scope="module")
def setup(out_dir):
    config = Config(frames=2, n=N, snapshots=3)
    target, u, frames = open_target(out_dir, config)
    storages = tuple(target.storages)
    strata, members = build_strata(u, config.strata, storages, config.sizes())
    faults = plan(u, strata, members, campaign_key(sha256_of(out_dir), 2, 0, config.strata, config.fault_model,
                                                   storages), 2)
    return dict(config=config, target=target, u=u, frames=frames, faults=faults)


def _bits(x) -> bytes:
    return np.ascontiguousarray(x).tobytes() + str((np.asarray(x).dtype, np.shape(x))).encode()


def _outcomes(setup, runner=None, naive=False, dataflow=True):
    eng = Engine(setup["target"], setup["u"], setup["frames"], setup["config"].thresholds, 3, runner=runner,
                 dataflow=dataflow)
    outs: dict[int, dict] = {}
    classify = eng._classify

    def keep(g, fault, r):
        outs[fault.id] = {k: _bits(v) for k, v in r.outputs.items()}
        return classify(g, fault, r)
    eng._classify = keep
    res = [eng.run(f, naive=naive) for f in setup["faults"]]
    outs["steps"] = sum(r.steps for r in res)
    return [r.outcome for r in res], outs


def _check_same(setup, runner=None):
    fast, fo = _outcomes(setup, runner)
    slow, so = _outcomes(setup, runner, naive=True)
    assert fast == slow
    assert fo["steps"] < so["steps"]                   # the fast paths simulated less
    sdc = [f.id for f, o in zip(setup["faults"], slow) if o.value.endswith("sdc")]
    assert all(fo[i] == so[i] for i in sdc)
    return slow


def test_the_dataflow_covers_every_data_storage(setup):
    t = setup["target"]
    assert t.sim.dataflow() is not None
    kinds = {u.kind for u in t.sim.dataflow().units}
    assert kinds >= {"enter", "dpu", "leave"}
    assert {f.storage for f in setup["faults"]} >= {"PARAM", "IO", "WORK", "FMAP", "WGT", "BIAS", "INSTR", "IREG"}


def test_run_traced_equals_a_full_run_on_random_flips(setup):
    """Byte-level check below the engine: outputs bit-identical, or converged where the full
    run's outputs are the golden ones."""
    t, feeds = setup["target"], setup["frames"][0]
    trace = t.trace(feeds)
    golden = {k: _bits(v) for k, v in t.execute(feeds).outputs.items()}
    rng = random.Random(0)
    live = [r for r in t.live if r.storage in ("PARAM", "IO", "WORK", "FMAP", "WGT", "BIAS")]
    seen = set()
    for _ in range(80):
        r = rng.choice(live)
        f = Flip(r.storage, r.offset + rng.randrange(r.nbytes), rng.randrange(8),
                 rng.randint(r.first_step, r.last_step))
        fast = t.run_traced(trace, [f])
        slow = {k: _bits(v) for k, v in t.execute(feeds, faults=[f]).outputs.items()}
        if fast.converged is not None:
            assert slow == golden, f
            seen.add("converged")
        else:
            assert {k: _bits(v) for k, v in fast.outputs.items()} == slow, f
            seen.add("differs" if slow != golden else "same")
    assert "converged" in seen and "differs" in seen


def test_fast_engine_equals_naive_unmitigated(setup):
    slow = _check_same(setup)
    assert {o.value for o in slow} >= {"masked", "due"}
    assert any(o.value.endswith("sdc") for o in slow)
    snap, _ = _outcomes(setup, dataflow=False)
    assert snap == slow


@pytest.mark.parametrize("names", ["secded", "secded-work", "crc", "clamp", "tmr", "tmr-crit",
                                   "clamp,tmr,secded-work,crc"])
def test_fast_engine_equals_naive_mitigated(setup, out_dir, names):
    t = setup["target"]
    ranking = [la.name for la in reversed(t.layers) if la.n_steps]       # any fixed ranking
    p = M.plan(M.parse(names), t, out_dir, calibration_frames(t), tmr_k=2,
               tmr_ranking=ranking if "tmr" in names.split(",") else None)
    runner = Mitigated(M, p)
    assert runner.plain == all(n.startswith(("secded", "crc")) for n in names.split(","))
    _check_same(setup, runner)


def _rows(db: Path):
    con = sqlite3.connect(db)
    try:
        return {k: campaign_db.rows(con, k) for k in ("faults", "strata", "storages")}
    finally:
        con.close()


def test_mitigated_campaign_rows_do_not_depend_on_workers(out_dir, tmp_path):
    config = Config(n=3, frames=2, snapshots=3, storages=("PARAM", "WORK", "FMAP"), mitigations=("clamp", "crc"))
    for workers, name in ((1, "one.db"), (2, "two.db")):
        run(prepare(out_dir, tmp_path / name, config, resume=False), workers)
    assert _rows(tmp_path / "one.db") == _rows(tmp_path / "two.db")
