import cv2
import numpy as np
import pytest
from onnx import TensorProto, helper

from lsc.data.preprocess import letterbox, preprocess
from lsc.calib.quantize import QuantConfig, quantize
from lsc.calib.sources import ArraySource, FolderSource, SyntheticSource, open_source
from lsc.errors import LscInputError
from tests.calib.nets import relu_chain, textured


def _model(c=3, size=32):
    n = helper.make_node("Relu", ["images"], ["out"], name="r")
    g = helper.make_graph([n], "g", [helper.make_tensor_value_info("images", TensorProto.FLOAT,
                                                                   [1, c, size, size])],
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_letterbox_and_yolo_convention():
    img = np.zeros((20, 40, 3), np.uint8)
    img[..., 0] = 255                                  # blue in BGR
    box = letterbox(img, (32, 32))
    assert box.shape == (32, 32, 3)
    assert (box[:8] == 114).all() and (box[24:] == 114).all() and (box[8:24, :, 0] == 255).all()
    x = preprocess(img, (1, 3, 32, 32))
    assert x.shape == (1, 3, 32, 32) and x.dtype == np.float32
    assert x[0, 2, 16, 16] == 1.0 and x[0, 0, 16, 16] == 0.0      # BGR → RGB
    assert x[0, 0, 0, 0] == pytest.approx(114 / 255)
    assert preprocess(img, (1, 1, 32, 32)).shape == (1, 1, 32, 32)
    with pytest.raises(LscInputError, match="preprocess"):
        preprocess(img, (1, 3, 32, 32), "nope")


def test_folder_source_skips_unreadable_and_counts(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((8, 8, 3), 40 * i, np.uint8))
    (tmp_path / "broken.jpg").write_bytes(b"not an image")
    (tmp_path / "notes.txt").write_text("ignored")
    src = FolderSource(tmp_path, _model())
    assert len(src) == 4
    feeds = list(src.iter_feeds())
    assert len(feeds) == 3 and src.unreadable == 1
    assert feeds[0][1]["images"].shape == (1, 3, 32, 32)


def test_folder_errors(tmp_path):
    m = _model()
    with pytest.raises(LscInputError, match="not found"):
        FolderSource(tmp_path / "missing", m)
    (tmp_path / "empty").mkdir()
    with pytest.raises(LscInputError, match="no .jpg"):
        FolderSource(tmp_path / "empty", m)
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(LscInputError, match="4 channels"):
        FolderSource(tmp_path, _model(c=4))
    with pytest.raises(LscInputError, match="not found"):
        open_source(tmp_path / "nothing.npz", m, None, 4)


def test_no_readable_image_is_an_input_error(tmp_path):
    for i in range(2):
        (tmp_path / f"{i}.png").write_bytes(b"\x89PNG garbage")
    m = relu_chain(size=32, uneven=False)
    with pytest.raises(LscInputError, match="no readable"):
        quantize(m, {n.name for n in m.graph.node}, FolderSource(tmp_path, m),
                 QuantConfig(size=1))


def test_arrays_npy_npz_and_errors(tmp_path):
    m = _model()
    x = textured(5)
    np.save(tmp_path / "a.npy", x)
    np.savez(tmp_path / "b.npz", images=x)
    np.savez(tmp_path / "c.npz", anything=x)
    for f in ("a.npy", "b.npz", "c.npz"):
        src = open_source(tmp_path / f, m, None, 4)
        assert isinstance(src, ArraySource) and len(src) == 5
        got = [f["images"] for _, f in src.iter_feeds()]
        assert {g.tobytes() for g in got} == {x[i:i + 1].tobytes() for i in range(5)}
    assert len(open_source(tmp_path / "a.npy", m, 2, 4)) == 2
    np.save(tmp_path / "shape.npy", x[:, :, :16])
    with pytest.raises(LscInputError, match="shape"):
        ArraySource(tmp_path / "shape.npy", m)
    np.save(tmp_path / "chan.npy", np.zeros((2, 4, 32, 32), np.float32))
    with pytest.raises(LscInputError, match="shape"):
        ArraySource(tmp_path / "chan.npy", m)
    np.save(tmp_path / "dtype.npy", (x * 255).astype(np.uint8))
    with pytest.raises(LscInputError, match="dtype"):
        ArraySource(tmp_path / "dtype.npy", m)
    np.savez(tmp_path / "keys.npz", a=x, b=x)
    with pytest.raises(LscInputError, match="model inputs"):
        ArraySource(tmp_path / "keys.npz", m)
    (tmp_path / "bad.npy").write_bytes(b"garbage")
    with pytest.raises(LscInputError, match="cannot read"):
        ArraySource(tmp_path / "bad.npy", m)
    with pytest.raises(LscInputError, match="expected an image folder"):
        (tmp_path / "x.txt").write_text("")
        open_source(tmp_path / "x.txt", m, None, 4)


def test_k_larger_than_pool(tmp_path):
    m = relu_chain(size=32, uneven=False)
    np.save(tmp_path / "a.npy", textured(3))
    for method in ("avis", "random", "kcenter"):
        with pytest.raises(LscInputError, match="larger than the calibration pool"):
            quantize(m, {n.name for n in m.graph.node}, ArraySource(tmp_path / "a.npy", m),
                     QuantConfig(size=4, method=method))


def test_synthetic_default_source():
    m = relu_chain(size=32, uneven=False)
    src = open_source(None, m, None, 3, seed=1)
    assert isinstance(src, SyntheticSource) and len(src) == 3
    feeds = list(src.iter_feeds([2, 0]))
    assert [i for i, _ in feeds] == [0, 2] and feeds[0][1]["images"].shape == (1, 3, 32, 32)
    msgs = []
    res = quantize(m, {n.name for n in m.graph.node}, src,
                   QuantConfig(size=2, bias_correction=False, equalization="off"),
                   log_fn=msgs.append)
    assert any("synthetic lunar" in s for s in msgs)
    assert res.report_sections["calibration"]["source"]["kind"] == "synthetic"
    with pytest.raises(LscInputError, match="1x3xHxW"):
        SyntheticSource(_model(c=1), 2)
