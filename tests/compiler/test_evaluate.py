"""`lsc eval` end to end on a tiny YOLOv8-seg: test split → compile → ORT + DPU → metrics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lsc.compiler import evaluate as ev
from lsc.errors import LscInputError

SEEDS = (0, 1)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    from lsc.models.export import export_yolov8_seg

    d = tmp_path_factory.mktemp("eval")
    model = d / "t.onnx"
    export_yolov8_seg(str(model), "n", imgsz=64, nc=2, width=0.0625, act="hardswish",
                      attention="additive", seed=0)
    out = d / "out"
    # default_pool/size equal to the RC/AVIS sizes (keeps the test in CI time); the default
    # row shares a compile with AVIS+BC only when the driver's default method is AVIS
    res = ev.evaluate(model, out, test_count=3, calib_pool=6, calib_size=3, random_seeds=SEEDS,
                      backends=("ort", "dpu"), default_pool=6, default_size=3, log=lambda m: None)
    return out, res


def test_outputs_written(result):
    out, res = result
    for name in ("eval.json", "eval.md", "predictions_lowlight.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0
    assert json.loads((out / "eval.json").read_text()) == json.loads(json.dumps(res))
    md = (out / "eval.md").read_text()
    assert md == ev.format_table(res)
    assert "N=6, K=3" in md and "seeds 0,1" in md
    assert [r["name"] for r in res["rows"]] == ["fp32_source", "fp32", *ev.METHODS]
    assert sum(1 for line in md.splitlines() if line.startswith("| INT8") or
               line.startswith("| FP32")) == len(res["rows"])
    assert (out / "predictions_lowlight.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".eval-")]  # work dir removed


def test_rows_metrics_and_seeds(result):
    _, res = result
    for r in res["rows"]:
        for b in ("ort", "dpu"):
            e = r["backends"][b]
            for k in ("map50_95", "map50", "mean_iou"):
                assert math.isfinite(e[k]) and 0.0 <= e[k] <= 1.0, (r["name"], b, k)
            assert len(e["per_config"]) == e["n"]
            assert e["map50_95"] == pytest.approx(np.mean([m["map50_95"] for m in e["per_config"]]))
    rows = {r["name"]: r for r in res["rows"]}
    assert [c["seed"] for c in rows["rc"]["configs"]] == list(SEEDS)
    assert not any(c["bias_correction"] for c in rows["rc"]["configs"])
    assert all(c["bias_correction"] and c["method"] == "random" for c in rows["rc_bc"]["configs"])
    assert rows["avis"]["configs"][0]["method"] == "avis"
    assert not rows["avis"]["configs"][0]["bias_correction"]
    from lsc.compiler.driver import DEFAULT_CALIB_METHOD
    d = rows["default"]["configs"][0]
    assert d["method"] == DEFAULT_CALIB_METHOD and d["bias_correction"]
    assert (d["pool"], d["size"]) == (6, 3)
    assert rows["default"]["same_configs_as"] == (["avis_bc"] if DEFAULT_CALIB_METHOD == "avis" else [])
    assert res["calibration"]["pool"] == 6 and res["calibration"]["size"] == 3
    assert res["test"]["count"] == 3 and len(res["test"]["scene_seeds"]) == 3


def test_fp32_runs_on_ort_only_and_int8_backends_agree(result):
    _, res = result
    for r in res["rows"]:
        o, d = r["backends"]["ort"], r["backends"]["dpu"]
        if r["runs_on"] == "ort-fp32":
            assert o == d
        else:
            # the simulator is bit-exact with ORT: identical detections, identical metrics
            assert o["per_config"] == d["per_config"], r["name"]


def test_recovery_matches_recomputation(result):
    _, res = result
    rows = {r["name"]: r for r in res["rows"]}
    for b in ("ort", "dpu"):
        ref = rows["fp32"]["backends"][b]["map50_95"]
        rc = rows["rc"]["backends"][b]["map50_95"]
        for r in res["rows"]:
            e = r["backends"][b]
            want = None if abs(ref - rc) < 1e-12 else (e["map50_95"] - rc) / (ref - rc)
            assert e["recovery"] == (None if want is None else pytest.approx(want))


def test_drop_and_recovery_formula():
    def row(name, m):
        return {"name": name, "backends": {"ort": {"map50_95": m}}}

    rows = [row("fp32", 0.802), row("rc", 0.749), row("rc_bc", 0.768), row("avis_bc", 0.786)]
    ev._add_drop_recovery(rows, ("ort",))
    got = {r["name"]: r["backends"]["ort"] for r in rows}
    assert got["avis_bc"]["recovery"] == pytest.approx((0.786 - 0.749) / (0.802 - 0.749))
    assert got["avis_bc"]["recovery"] == pytest.approx(0.698, abs=1e-3)  # the paper's 69.8%
    assert got["rc"]["recovery"] == 0.0 and got["fp32"]["recovery"] == pytest.approx(1.0)
    assert got["rc_bc"]["drop_pct"] == pytest.approx(100 * (0.802 - 0.768) / 0.802)
    flat = [row("fp32", 0.0), row("rc", 0.0)]
    ev._add_drop_recovery(flat, ("ort",))
    assert flat[1]["backends"]["ort"]["recovery"] is None
    assert flat[1]["backends"]["ort"]["drop_pct"] is None


def test_test_split_is_the_dataset_split():
    from lsc.data.lunar import generate_scene, scene_spec

    images, gts, seeds, regimes = ev.lunar_test_split(2, (64, 64), data_seed=0)
    s, reg, params = scene_spec(0, "test", 1)
    sc = generate_scene(s, (64, 64), params)
    assert seeds[1] == s and regimes[1] == reg
    assert np.array_equal(images[1], sc.image)
    assert np.array_equal(gts[1].masks, sc.masks) and np.array_equal(gts[1].classes, sc.classes)


def test_bad_input(tmp_path):
    with pytest.raises(LscInputError):
        ev.evaluate(tmp_path / "missing.onnx", tmp_path / "o", test_count=1)
    with pytest.raises(LscInputError):
        ev.parse_int_list("0,x", "--seeds")
    with pytest.raises(LscInputError):
        ev.parse_names("ort,gpu", ev.BACKENDS, "--backends")
    with pytest.raises(LscInputError):
        ev.evaluate(tmp_path / "missing.onnx", tmp_path / "o", test_count=0)
    with pytest.raises(LscInputError):
        ev.evaluate(tmp_path / "missing.onnx", tmp_path / "o", calib_pool=4, calib_size=8)


def test_cli_bad_input_is_one_line_error(tmp_path, capsys):
    from lsc.cli import main

    assert main(["eval", str(tmp_path / "missing.onnx"), "-o", str(tmp_path / "o")]) == 2
    assert main(["eval", str(tmp_path / "missing.onnx"), "-o", str(tmp_path / "o"),
                 "--seeds", "a"]) == 2
    err = capsys.readouterr().err
    assert err.count("lsc: error:") == 2


def test_missing_matplotlib_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """Without the `eval` extra, lsc eval stops at once (exit 2 naming the extra) instead of
    measuring its whole table and dying on the figure (issue 17)."""
    import sys

    from lsc.cli import main

    monkeypatch.setitem(sys.modules, "matplotlib", None)      # import matplotlib → ImportError
    model = tmp_path / "m.onnx"
    model.write_bytes(b"")                  # never read: the check comes first
    assert main(["eval", str(model), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "matplotlib" in err and "lsc[eval]" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_lowlight_frame_prefers_low_light_regimes():
    imgs = [np.full((4, 4, 3), v, np.uint8) for v in (10, 50, 30, 5)]
    assert ev.lowlight_index(imgs, ["nominal", "dark", "low_sun", "bright"]) == 2
    assert ev.lowlight_index(imgs, ["nominal"] * 4) == 3


def test_per_class_and_by_area_figures(result):
    """Every run carries per-class AP (rock, crater) and the AREA_RANGES figures; the
    ground-truth counts per size are those of the test split's masks."""
    out, res = result
    _, gts, _, _ = ev.lunar_test_split(3, (64, 64), data_seed=0)
    areas = np.concatenate([g.masks.sum(axis=(1, 2)) for g in gts])
    classes = np.concatenate([g.classes for g in gts])
    for r in res["rows"]:
        for b in ("ort", "dpu"):
            for m in r["backends"][b]["per_config"]:
                assert list(m["per_class_ap"]) == ["rock", "crater"]
                assert m["num_gt"] == areas.size
                for name in ("rock", "crater"):
                    has_gt = bool(np.any(classes == ("rock", "crater").index(name)))
                    assert (m["per_class_ap"][name] >= 0.0) == has_gt
                    assert m["per_class_ap"][name] <= 1.0
                assert list(m["by_area"]) == list(ev.AREA_RANGES)
                for rng, e in m["by_area"].items():
                    lo, hi = ev.AREA_RANGES[rng]
                    assert e["area_range"] == [lo, hi]
                    assert e["num_gt"] == int(np.count_nonzero((areas >= lo) & (areas <= hi)))
                    assert (e["map50_95"] == -1.0) == (e["num_gt"] == 0)
                    assert -1.0 <= e["map50"] <= 1.0 and list(e["per_class_ap"]) == ["rock", "crater"]
                assert sum(e["num_gt"] for e in m["by_area"].values()) == m["num_gt"]
    md = (out / "eval.md").read_text()
    assert "## FP32 by class and size" in md
    assert "| class | all | " + " | ".join(ev.AREA_RANGES) + " |" in md


def test_size_table_cells(result):
    import copy

    _, res = result
    res = copy.deepcopy(res)
    for b in res["backends"]:
        m = next(r for r in res["rows"] if r["name"] == "fp32")["backends"][b]["per_config"][0]
        m.update(map50_95=0.25, num_gt=7, per_class_ap={"rock": 0.5, "crater": -1.0})
        m["by_area"] = {k: {"area_range": list(v), "map50_95": 0.125 * (i + 1), "map50": 0.5, "num_gt": i,
                            "per_class_ap": {"rock": 0.1 * (i + 1), "crater": -1.0}}
                        for i, (k, v) in enumerate(ev.AREA_RANGES.items())}
    lines = ev.format_table(res).splitlines()
    assert "| all classes | 0.250 | 0.125 | 0.250 | 0.375 |" in lines
    assert "| rock | 0.500 | 0.100 | 0.200 | 0.300 |" in lines
    assert "| crater | – | – | – | – |" in lines
    assert "| ground-truth instances | 7 | 0 | 1 | 2 |" in lines
    for r in res["rows"]:  # an eval.json from before the by-area figures: main table only
        for b in res["backends"]:
            for m in r["backends"][b]["per_config"]:
                m.pop("by_area", None)
    assert "by class and size" not in ev.format_table(res)


def test_fmt_prints_a_tiny_negative_as_zero():
    # a source-model row a hair above the reference: drop -1e-5 % must not print "-0.0%"
    assert ev._fmt(-1e-5, pct=True) == "0.0%"
    assert ev._fmt(-1e-5) == "0.000"
    assert ev._fmt(-0.06, pct=True) == "-0.1%"
    assert ev._fmt(0.5804, 0.0021) == "0.580 ± 0.002"
    assert ev._fmt(None) == "–" and ev._fmt(float("nan")) == "–"


def _toy_split(n=6, hw=24, seed=0):
    """Ground truth squares and noisy predictions (shifted, some false positives, random
    scores): a dataset with a mAP well inside (0, 1)."""
    rng = np.random.default_rng(seed)
    gts, preds = [], []
    for _ in range(n):
        k = int(rng.integers(1, 5))
        gm = np.zeros((k, hw, hw), bool)
        gc = rng.integers(0, 2, k)
        for j in range(k):
            y, x = rng.integers(0, hw - 10, 2)
            gm[j, y:y + int(rng.integers(6, 10)), x:x + int(rng.integers(6, 10))] = True
        pm, pc = [], []
        for j in range(k):
            dy, dx = rng.integers(-1, 2, 2)
            pm.append(np.roll(gm[j], (int(dy), int(dx)), axis=(0, 1)))
            pc.append(gc[j] if rng.random() < 0.8 else 1 - gc[j])
        for _ in range(int(rng.integers(0, 3))):
            m = np.zeros((hw, hw), bool)
            y, x = rng.integers(0, hw - 6, 2)
            m[y:y + 5, x:x + 5] = True
            pm.append(m)
            pc.append(int(rng.integers(0, 2)))
        pm = np.array(pm, bool).reshape(-1, hw, hw)
        gts.append(ev._Packed(np.zeros((k, 4)), np.ones(k), gc, gm))
        preds.append(ev._Packed(np.zeros((len(pc), 4)), rng.random(len(pc)), pc, pm))
    return ev._PackedGts(gts), preds


@pytest.mark.parametrize("hw", [24, 21])      # packed masks used as stored / repacked
def test_match_lists_recompute_coco_map_exactly_for_any_resample(hw):
    from lsc.tasks.yoloseg import evaluate_masks

    gts, preds = _toy_split(hw=hw)
    lists = ev.MatchLists(gts, preds)
    m = evaluate_masks(gts, preds)
    assert 0.05 < m.map50_95 < 0.95
    assert lists.map(np.ones(len(gts), np.int64)) == (m.map50_95, m.map50)
    w = ev.bootstrap_weights(len(gts), 5, seed=3)
    assert w.shape == (5, len(gts)) and (w.sum(axis=1) == len(gts)).all()
    for row in w:
        idx = [i for i in range(len(gts)) for _ in range(int(row[i]))]
        want = evaluate_masks([gts[i] for i in idx], [preds[i] for i in idx])
        assert lists.map(row) == pytest.approx((want.map50_95, want.map50), abs=1e-12)
    boot = lists.bootstrap(w)
    assert boot["map50_95"].shape == (5,)
    assert np.array_equal(ev.bootstrap_weights(len(gts), 5, seed=3), w)


def test_interval_of_constant_and_spread_values():
    assert ev._interval(np.full(10, 0.5)) == [0.5, 0.5]
    lo, hi = ev._interval(np.linspace(0, 1, 1001))
    assert lo == pytest.approx(0.025) and hi == pytest.approx(0.975)
    assert ev._interval(np.full(3, np.nan)) is None


def test_bootstrap_intervals_in_eval_json_and_table(result):
    out, res = result
    bt = res["bootstrap"]
    assert bt["resamples"] == ev.BOOTSTRAP_RESAMPLES and bt["level"] == 0.95
    rows = {r["name"]: r for r in res["rows"]}
    for r in res["rows"]:
        for b in ("ort", "dpu"):
            e = r["backends"][b]
            lo, hi = e["map50_95_ci"]
            assert 0.0 <= lo <= hi <= 1.0
            assert e["map50_ci"][0] <= e["map50_ci"][1]
            for k in ("drop_pct", "recovery"):
                assert (e[k + "_ci"] is None) == (e[k] is None), (r["name"], k)
            assert r["name"] not in e["overlaps"]
            for o in e["overlaps"]:          # symmetric
                assert r["name"] in rows[o]["backends"][b]["overlaps"]
        # the simulator is bit-exact: the same resampled figures
        assert r["backends"]["ort"]["map50_95_ci"] == r["backends"]["dpu"]["map50_95_ci"]
    fp = rows["fp32"]["backends"]["ort"]
    if fp["drop_pct"] is not None:
        assert fp["drop_pct_ci"] == [0.0, 0.0]
    if rows["rc"]["backends"]["ort"]["recovery"] is not None:
        assert rows["rc"]["backends"]["ort"]["recovery_ci"] == [0.0, 0.0]
    md = (out / "eval.md").read_text()
    assert "95 % bootstrap interval over test images (1000 resamples" in md
    assert "Rows within each other's mAP50-95 intervals (ort, dpu):" in md
    lo, hi = rows["rc"]["backends"]["ort"]["map50_95_ci"]
    assert f"[{lo:.3f}, {hi:.3f}]" in md


def test_overlap_note_lists_overlapping_rows_only():
    def row(name, ci):
        return {"name": name, "label": name.upper(), "runs_on": "int8", "configs": [],
                "backends": {"ort": {"n": 1, "map50_95": 0.5, "map50_95_std": 0, "map50": 0.5,
                                     "map50_std": 0, "mean_iou": 0.5, "mean_iou_std": 0,
                                     "drop_pct": 0.0, "recovery": None, "map50_95_ci": ci}}}

    rows = [row("a", [0.1, 0.2]), row("b", [0.15, 0.3]), row("c", [0.31, 0.4])]
    for r in rows:
        ci = r["backends"]["ort"]["map50_95_ci"]
        r["backends"]["ort"]["overlaps"] = [
            o["name"] for o in rows if o is not r and ci[0] <= o["backends"]["ort"]["map50_95_ci"][1]
            and o["backends"]["ort"]["map50_95_ci"][0] <= ci[1]]
    notes = ev._interval_notes({"bootstrap": {"level": 0.95, "resamples": 10, "seed": 0},
                                "rows": rows, "backends": ["ort"]})
    assert notes[-1] == "Rows within each other's mAP50-95 intervals (ort): A ~ B."
