"""Dataset writer: COCO / YOLO-seg round trips, determinism, split seeds."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from lsc.data.lunar import LunarSource, generate_scene, mask_polygon, scene_spec, write_dataset
from lsc.errors import LscInputError

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools vs numpy 2

SIZE = (96, 128)
SPLITS = {"train": 3, "val": 1, "test": 1, "calib": 2}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("lunar") / "ds"
    manifest = write_dataset(out, SPLITS, size=SIZE, seed=1)
    return out, manifest


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _raster(poly_norm, h, w):
    pts = np.floor(np.asarray(poly_norm, dtype=np.float64).reshape(-1, 2) * [w, h]).astype(np.int32)
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, [pts], 1)
    return m.astype(bool)


def test_layout_and_manifest(dataset):
    out, manifest = dataset
    files = _files(out)
    for split, n in SPLITS.items():
        assert sum(f.startswith(f"images/{split}/") for f in files) == n
        assert sum(f.startswith(f"labels/{split}/") for f in files) == n
        assert f"annotations/instances_{split}.json" in files
        assert manifest["splits"][split]["count"] == n
    assert "dataset.yaml" in files and "manifest.json" in files
    on_disk = json.loads(files["manifest.json"])
    assert on_disk["splits"].keys() == SPLITS.keys() and on_disk["size"] == list(SIZE)
    seeds = [f["scene_seed"] for s in on_disk["splits"].values() for f in s["frames"]]
    assert len(seeds) == len(set(seeds)) == sum(SPLITS.values())
    assert "names:\n  0: rock\n  1: crater" in files["dataset.yaml"].decode()


def test_coco_round_trip(dataset):
    from pycocotools import mask as mask_util
    from pycocotools.coco import COCO

    out, _ = dataset
    for split, n in SPLITS.items():
        coco = COCO(str(out / "annotations" / f"instances_{split}.json"))
        assert sorted(coco.getImgIds()) == list(range(1, n + 1))
        for img in coco.loadImgs(coco.getImgIds()):
            i = img["id"] - 1
            s, _, params = scene_spec(1, split, i)
            sc = generate_scene(s, SIZE, params)
            png = cv2.imread(str(out / "images" / split / img["file_name"]))[..., ::-1]
            assert np.array_equal(png, sc.image)
            anns = coco.loadAnns(coco.getAnnIds(imgIds=[img["id"]]))
            assert len(anns) == len(sc.classes)
            for k, a in enumerate(anns):
                assert np.array_equal(coco.annToMask(a).astype(bool), sc.masks[k])
                assert np.array_equal(mask_util.decode(a["segmentation"]).astype(bool), sc.masks[k])
                assert a["category_id"] == sc.classes[k] + 1
                assert a["area"] == int(sc.masks[k].sum())
                x1, y1, x2, y2 = sc.boxes[k]
                assert a["bbox"] == pytest.approx([x1, y1, x2 - x1, y2 - y1])
                assert a["bbox"] == pytest.approx(mask_util.toBbox(a["segmentation"]).tolist())


def test_yolo_polygons_rasterize_back(dataset):
    out, _ = dataset
    h, w = SIZE
    ious = []
    for split, n in SPLITS.items():
        for i in range(n):
            s, _, params = scene_spec(1, split, i)
            sc = generate_scene(s, SIZE, params)
            lines = (out / "labels" / split / f"{split}_{i:06d}.txt").read_text().splitlines()
            assert len(lines) == len(sc.classes)
            for k, line in enumerate(lines):
                vals = line.split()
                assert int(vals[0]) == sc.classes[k]
                coords = np.array(vals[1:], dtype=np.float64)
                assert len(coords) >= 2 and len(coords) % 2 == 0
                assert ((coords > 0) & (coords < 1)).all()
                r = _raster(coords, h, w)
                ious.append((r & sc.masks[k]).sum() / (r | sc.masks[k]).sum())
    assert min(ious) > 0.8 and np.mean(ious) > 0.95


def test_mask_polygon_keeps_holes_and_parts():
    m = np.zeros((40, 60), bool)
    m[5:30, 5:30] = True
    m[12:22, 12:22] = False      # hole
    m[10:20, 40:55] = True       # second part
    r = _raster(mask_polygon(m) / [60, 40], 40, 60)
    assert (r & m).sum() / (r | m).sum() > 0.9
    assert not r[14:20, 14:20].any()
    assert mask_polygon(np.zeros((4, 4), bool)).shape == (0, 2)
    np.testing.assert_array_equal(mask_polygon(m, (5, 5, 55, 30)), mask_polygon(m))


def test_byte_identical_rewrite(dataset, tmp_path):
    out, _ = dataset
    again = tmp_path / "again"
    write_dataset(again, SPLITS, size=SIZE, seed=1)
    a, b = _files(out), _files(again)
    assert a.keys() == b.keys()
    for name in a:
        if name == "manifest.json":
            ma, mb = json.loads(a[name]), json.loads(b[name])
            ma.pop("generation_seconds"), mb.pop("generation_seconds")
            assert ma == mb
        else:
            assert a[name] == b[name], name


def test_calib_split_matches_lunar_source(dataset):
    out, _ = dataset
    src = LunarSource(2, SIZE, seed=1)
    for i in range(2):
        png = cv2.imread(str(out / "images" / "calib" / f"calib_{i:06d}.png"))[..., ::-1]
        assert np.array_equal(png, src.image(i))


def test_refuses_non_empty_dir_and_overwrites(tmp_path):
    d = tmp_path / "ds"
    d.mkdir()
    (d / "keep.txt").write_text("x")
    with pytest.raises(LscInputError, match="not empty"):
        write_dataset(d, {"train": 1}, size=(32, 32))
    write_dataset(d, {"train": 1}, size=(32, 32), formats=("yolo",), overwrite=True)
    assert not (d / "keep.txt").exists() and (d / "images" / "train" / "train_000000.png").exists()
    assert not (d / "annotations").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no partial directory left behind


@pytest.mark.parametrize("kwargs", [
    dict(splits={"holdout": 2}), dict(splits={"train": -1}), dict(splits={}),
    dict(formats=("voc",)), dict(formats=()), dict(size=(4, 4)), dict(seed=-3),
])
def test_bad_arguments(tmp_path, kwargs):
    args = dict(splits={"train": 1}, size=(32, 32))
    args.update(kwargs)
    with pytest.raises(LscInputError):
        write_dataset(tmp_path / "ds", **args)
    assert not (tmp_path / "ds").exists()
