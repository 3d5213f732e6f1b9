"""`lsc predict`: the deployed pipeline on the bundled sample scene, overlays, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from lsc.cli import main
from lsc.compiler.predict import (_box_to_image, _masks_to_image, predict, render_sample,
                                  sample_path)
from lsc.data.preprocess import letterbox, placement
from lsc.errors import LscInputError

MODEL = Path(__file__).resolve().parents[2] / "examples/models/yolov8n_seg_lunar_trained_320.onnx"


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory) -> Path:
    from lsc.compiler.config import CompileOptions
    from lsc.compiler.driver import compile_model

    out = tmp_path_factory.mktemp("predict") / "trained.lsc"
    compile_model(CompileOptions(model=MODEL, out_dir=out, calib_pool=8, calib_size=4,
                                 bias_correction=False, reconstruct=False),
                  log=lambda m: None)
    return out


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _predict_json(argv, capsys) -> dict:
    rc, out, err = _run(["predict", *argv, "--json"], capsys)
    assert rc == 0, err
    return json.loads(out)


def test_bundled_sample_is_the_generators_scene():
    img = cv2.imread(str(sample_path()), cv2.IMREAD_COLOR)
    assert img is not None and np.array_equal(img, render_sample())


def test_placement_maps_letterboxed_boxes_and_masks_back():
    p = placement((360, 480), (320, 320))
    assert (p.top, p.left, p.height, p.width) == (40, 0, 240, 320)
    img = np.zeros((360, 480, 3), np.uint8)
    img[90:180, 120:240] = 255
    boxed = letterbox(img, (320, 320))
    ys, xs = np.nonzero(boxed[:, :, 0] > 127)
    box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)
    assert np.allclose(_box_to_image(box, p, (360, 480)), (120, 90, 240, 180), atol=1.5)
    mask = _masks_to_image((boxed[None, :, :, 0] > 127), p, (360, 480))[0]
    assert mask.shape == (360, 480)
    assert abs(int(mask.sum()) - 90 * 120) < 0.03 * 90 * 120
    assert mask[135, 180] and not mask[20, 20]


def test_predict_sample_dpu_equals_ort_and_is_deterministic(out_dir, capsys):
    dpu = _predict_json([out_dir, "--sample", "--backend", "dpu"], capsys)
    ort = _predict_json([out_dir, "--sample", "--backend", "ort"], capsys)
    again = _predict_json([out_dir, "--sample", "--backend", "dpu"], capsys)
    assert dpu["backend"] == "dpu" and ort["backend"] == "ort"
    (img,) = dpu["images"]
    assert (img["width"], img["height"]) == (480, 360)
    dets = img["detections"]
    assert len(dets) >= 5                     # the trained model finds the scene's objects
    assert {d["class_name"] for d in dets} == {"rock", "crater"}
    assert img == ort["images"][0] == again["images"][0]   # the DPU is bit-exact to ORT
    scores = [d["score"] for d in dets]
    assert scores == sorted(scores, reverse=True) and min(scores) > 0.25
    for d in dets:
        x1, y1, x2, y2 = d["box"]
        assert 0 <= x1 < x2 <= 480 and 0 <= y1 < y2 <= 360
        assert 0 < d["mask_area"] <= (x2 - x1 + 2) * (y2 - y1 + 2)
    fp32 = _predict_json([out_dir, "--sample", "--backend", "fp32"], capsys)["images"][0]
    for d in (d for d in dets if d["score"] > 0.6):        # INT8 keeps what FP32 sees
        assert max(_iou(d["box"], e["box"]) for e in fp32["detections"]
                   if e["class_id"] == d["class_id"]) > 0.7, d


def _iou(a, b) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    area = lambda r: (r[2] - r[0]) * (r[3] - r[1])  # noqa: E731
    return w * h / (area(a) + area(b) - w * h)


def test_predict_maps_back_to_the_original_resolution(out_dir, tmp_path, capsys):
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), cv2.resize(render_sample(), (960, 720), interpolation=cv2.INTER_LINEAR))
    small = _predict_json([out_dir, "--sample", "--backend", "ort"], capsys)["images"][0]
    large = _predict_json([out_dir, big, "--backend", "ort"], capsys)["images"][0]
    assert (large["width"], large["height"]) == (960, 720)
    top = [d for d in small["detections"] if d["score"] > 0.6]
    for d in top:                         # the same object, at twice the coordinates
        match = [e for e in large["detections"] if e["class_id"] == d["class_id"]
                 and np.allclose(e["box"], 2 * np.array(d["box"]), atol=8)]
        assert match, d
        assert 2.5 * d["mask_area"] < match[0]["mask_area"] < 6 * d["mask_area"]


def test_save_writes_overlay_and_json(out_dir, tmp_path, capsys):
    save = tmp_path / "pred"
    res = _predict_json([out_dir, "--sample", "--save", save], capsys)
    assert sorted(p.name for p in save.iterdir()) == ["lunar_sample.json", "lunar_sample.png"]
    assert sorted(res["saved"]) == sorted(str(p) for p in save.iterdir())
    doc = json.loads((save / "lunar_sample.json").read_text())
    assert doc["detections"] == res["images"][0]["detections"] and doc["backend"] == "dpu"
    overlay = cv2.imread(str(save / "lunar_sample.png"), cv2.IMREAD_COLOR)
    src = render_sample()
    assert overlay.shape == src.shape
    changed = np.any(overlay != src, axis=2)
    total_mask = sum(d["mask_area"] for d in doc["detections"])
    assert changed.sum() >= 0.5 * total_mask        # masks blended, boxes and labels drawn
    x1, y1, x2, y2 = (int(round(v)) for v in doc["detections"][0]["box"])
    assert changed[y1 + 3:y2 - 3, x1].any() and changed[y1, x1 + 3:x2 - 3].any()  # its box
    rc, out, _ = _run(["predict", out_dir, "--sample", "--save", save], capsys)
    assert rc == 0 and "mask" in out and "wrote 2 file(s)" in out


def test_text_output_lists_detections(out_dir, capsys):
    rc, out, err = _run(["predict", out_dir, "--sample", "--backend", "fp32"], capsys)
    assert rc == 0, err
    assert out.startswith("backend fp32:") and "detection(s)" in out
    assert any(ln.strip().startswith(("rock", "crater")) and ln.rstrip().endswith("px")
               for ln in out.splitlines())


def test_unreadable_files_are_skipped_and_counted(out_dir, tmp_path, capsys):
    bad = tmp_path / "notes.png"
    bad.write_text("not an image\n")
    rc, out, err = _run(["predict", out_dir, bad, tmp_path / "missing.jpg", "--sample",
                         "--json"], capsys)
    assert rc == 0, err
    res = json.loads(out)
    assert len(res["images"]) == 1
    assert [Path(s["path"]).name for s in res["skipped"]] == ["notes.png", "missing.jpg"]
    assert err.count("warning: skipped") == 2
    rc, out, err = _run(["predict", out_dir, bad, tmp_path / "missing.jpg"], capsys)
    assert rc == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1] == ("lsc: error: none of the 2 input file(s) is a "
                                            "readable image")


def test_missing_backend_artifact_names_what_out_dir_has(out_dir, tmp_path, capsys):
    only_ort = tmp_path / "only_ort"
    only_ort.mkdir()
    for name in ("report.json", "quantized.onnx"):
        shutil.copy(out_dir / name, only_ort / name)
    rc, out, err = _run(["predict", only_ort, "--sample"], capsys)
    assert rc == 2 and out == ""
    assert err.strip() == ("lsc: error: " + f"{only_ort} holds no artifact for backend 'dpu' "
                           "(it has: ort)")
    rc, _, err = _run(["predict", out_dir], capsys)
    assert rc == 2 and "give at least one IMAGE" in err
    with pytest.raises(LscInputError, match="--conf"):
        predict(out_dir, [sample_path()], conf=1.5)


def test_python_api_keeps_masks_and_saves_like_the_cli(out_dir, tmp_path, capsys):
    from lsc.compiler.predict import save

    result = predict(out_dir, [sample_path()], backend="ort")
    (pred,) = result.predictions
    assert pred.masks.shape == (len(pred.detections), 360, 480) and pred.masks.dtype == bool
    assert [int(m.sum()) for m in pred.masks] == [d.mask_area for d in pred.detections]
    api_dir, cli_dir = tmp_path / "api", tmp_path / "cli"
    assert [p.name for p in save(result, api_dir)] == ["lunar_sample.png", "lunar_sample.json"]
    rc, _, err = _run(["predict", out_dir, "--sample", "--backend", "ort", "--save", cli_dir],
                      capsys)
    assert rc == 0, err
    for name in ("lunar_sample.png", "lunar_sample.json"):
        assert (api_dir / name).read_bytes() == (cli_dir / name).read_bytes()
    lean = predict(out_dir, [sample_path()], backend="ort", keep_masks=False).predictions[0]
    assert lean.detections == pred.detections and lean.masks.size == 0
    with pytest.raises(LscInputError, match="keep_masks"):
        save(predict(out_dir, [sample_path()], keep_masks=False), tmp_path / "x")
