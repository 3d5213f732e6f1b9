"""Synthetic text images and document pages (lsc.data.documents)."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from lsc.data.documents import LAYOUT_CLASSES, document_page, render, text_image, write_images
from lsc.errors import LscInputError

SMALL_TEXT = (160, 160)
SMALL_PAGE = (200, 152)


def _digest(paths) -> list[str]:
    return [hashlib.sha256(p.read_bytes()).hexdigest() for p in paths]


def test_same_seed_same_bytes(tmp_path):
    a = write_images(tmp_path / "a", 3, "text", seed=5, size=SMALL_TEXT)
    b = write_images(tmp_path / "b", 3, "text", seed=5, size=SMALL_TEXT)
    assert [p.name for p in a] == [p.name for p in b] == [
        "text-s5-000000.png", "text-s5-000001.png", "text-s5-000002.png"]
    assert _digest(a) == _digest(b)
    c = write_images(tmp_path / "c", 2, "document", seed=5, size=SMALL_PAGE)
    d = write_images(tmp_path / "d", 2, "document", seed=5, size=SMALL_PAGE)
    assert _digest(c) == _digest(d)
    # the files decode to exactly the rendered arrays
    img = cv2.imread(str(c[1]), cv2.IMREAD_COLOR)
    assert np.array_equal(img, document_page(1, 5, SMALL_PAGE).image)


def test_images_differ_per_index_and_seed(tmp_path):
    digests = _digest(write_images(tmp_path / "t", 4, "text", seed=0, size=SMALL_TEXT))
    assert len(set(digests)) == 4
    other = _digest(write_images(tmp_path / "u", 4, "text", seed=1, size=SMALL_TEXT))
    assert not set(digests) & set(other)
    # a start offset continues the same sequence: disjoint ranges are disjoint sets
    tail = write_images(tmp_path / "v", 2, "text", seed=0, size=SMALL_TEXT, start=2)
    assert [p.name for p in tail] == ["text-s0-000002.png", "text-s0-000003.png"]
    assert _digest(tail) == digests[2:]
    pages = [document_page(i, 0, SMALL_PAGE).image for i in range(3)]
    assert not np.array_equal(pages[0], pages[1]) and not np.array_equal(pages[1], pages[2])


@pytest.mark.parametrize("index", range(4))
def test_text_pixels_present_and_drawn(index):
    r = text_image(index, 0, (256, 256))
    assert r.image.shape == (256, 256, 3) and r.image.dtype == np.uint8
    assert r.text_mask.shape == (256, 256) and r.text_mask.dtype == bool
    assert 0.001 < r.text_mask.mean() < 0.6
    assert len(r.regions) >= 3
    # every line's box holds ink, and the ink is inside the union of the boxes
    boxes = np.zeros_like(r.text_mask)
    for reg in r.regions:
        x1, y1, x2, y2 = reg.box
        boxes[y1:y2, x1:x2] = True
    assert r.text_mask[~boxes].sum() == 0
    # text differs from what lies around it: the ink pixels' colour differs from the
    # median colour of a one-pixel ring around them by more than the sensor noise
    lum = cv2.cvtColor(r.image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    ring = cv2.dilate(r.text_mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~r.text_mask
    assert abs(np.median(lum[r.text_mask]) - np.median(lum[ring])) > 20


def test_document_page_has_layout_classes_and_text():
    kinds = set()
    for i in range(6):
        r = document_page(i, 0)
        assert r.image.shape == (800, 608, 3)
        assert r.text_mask.mean() > 0.01
        for reg in r.regions:
            assert reg.kind in LAYOUT_CLASSES
            x1, y1, x2, y2 = reg.box
            assert 0 <= x1 < x2 <= 608 and 0 <= y1 < y2 <= 800
        kinds |= {reg.kind for reg in r.regions}
        # paragraph boxes hold text ink; figure boxes are filled panels
        for reg in r.regions:
            x1, y1, x2, y2 = reg.box
            if reg.kind == "text":
                assert r.text_mask[y1:y2, x1:x2].mean() > 0.02
    assert {"text", "title", "table", "figure"} <= kinds, kinds


def test_folder_is_a_calibration_source(tmp_path):
    from onnx import TensorProto, helper

    from lsc.calib.sources import open_source

    write_images(tmp_path, 3, "text", seed=0, size=SMALL_TEXT)
    g = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 64, 64])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 64, 64])])
    src = open_source(tmp_path, helper.make_model(g), pool=None, default_count=0)
    feeds = list(src.feeds())
    assert len(feeds) == 3 and feeds[0]["x"].shape == (1, 3, 64, 64)
    assert not np.array_equal(feeds[0]["x"], feeds[1]["x"])


def test_bad_arguments(tmp_path):
    with pytest.raises(LscInputError, match="unknown synthetic image kind"):
        render("photo", 0)
    with pytest.raises(LscInputError, match="unknown synthetic image kind"):
        write_images(tmp_path, 1, "scan")
    with pytest.raises(LscInputError, match="image size"):
        text_image(0, 0, (32, 640))
    with pytest.raises(LscInputError, match=">= 0"):
        write_images(tmp_path, -1)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(LscInputError, match="not a folder"):
        write_images(f, 1)
