import numpy as np
import onnx
import pytest

from lsc.backends.ort.backend import OrtBackend
from lsc.calib.quantize import QuantConfig, quantize
from lsc.calib.sources import ArraySource
from lsc.errors import LscInputError
from lsc.ir.ort import make_session
from tests.calib.nets import dpu_nodes, mixed_net, textured


def test_runs_quantized_model_from_path_and_proto(tmp_path):
    m = mixed_net(size=16)
    np.save(tmp_path / "a.npy", textured(4, 16))
    res = quantize(m, dpu_nodes(m), ArraySource(tmp_path / "a.npy", m),
                   QuantConfig(size=2, method="random", bias_correction=False, eval_samples=1))
    path = tmp_path / "quantized.onnx"
    onnx.save(res.model, str(path))
    be = OrtBackend()
    x = {"images": textured(1, 16, seed=5)}
    a = be.run(path, x)
    b = be.run(res.model, x)
    art = be.compile(path)
    c = be.run(art, x)
    assert list(a) == ["scores", "logits"]
    want = make_session(res.model).run(None, x)
    for out in (a, b, c):
        for got, ref in zip(out.values(), want):
            assert np.array_equal(got, ref)


def test_bad_feeds_and_paths(tmp_path):
    m = mixed_net(size=16)
    be = OrtBackend()
    with pytest.raises(LscInputError, match="missing"):
        be.run(m, {"x": np.zeros((1, 3, 16, 16), np.float32)})
    with pytest.raises(LscInputError, match="dtype"):
        be.run(m, {"images": np.zeros((1, 3, 16, 16), np.float64)})
    with pytest.raises(LscInputError, match="shape"):
        be.run(m, {"images": np.zeros((1, 3, 8, 16), np.float32)})
    with pytest.raises(LscInputError, match="not found"):
        be.run(tmp_path / "nope.onnx", {})
    (tmp_path / "bad.onnx").write_bytes(b"junk")
    with pytest.raises(LscInputError, match="cannot read"):
        be.run(tmp_path / "bad.onnx", {})
