import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from lsc.compiler.importer import CANONICAL_OPSET, import_model, parse_input_shapes
from lsc.errors import LscInputError
from lsc.ir.ort import run
from tests.conftest import tiny_conv_model


def test_parse_input_shapes():
    assert parse_input_shapes(["images=1x3x640x640"]) == {"images": (1, 3, 640, 640)}
    for bad in ["images", "images=", "images=1x3x", "=1x3", "images=1,3", "images=0x3"]:
        with pytest.raises(LscInputError):
            parse_input_shapes([bad])
    with pytest.raises(LscInputError, match="twice"):
        parse_input_shapes(["a=1", "a=2"])


def test_import_static(tiny_model_path):
    imp = import_model(tiny_model_path)
    assert imp.opset == 17 and len(imp.sha256) == 64
    shapes = {o.name: [d.dim_value for d in o.type.tensor_type.shape.dim]
              for o in imp.model.graph.output}
    assert shapes["out"] == [1, 4, 16, 16]


def test_dynamic_needs_pinning(tiny_dynamic_model_path):
    with pytest.raises(LscInputError, match=r"images.*--input-shape images=1x3xNxN|--input-shape"):
        import_model(tiny_dynamic_model_path)
    imp = import_model(tiny_dynamic_model_path, {"images": (1, 3, 32, 32)})
    out = imp.model.graph.output[0]
    assert [d.dim_value for d in out.type.tensor_type.shape.dim] == [1, 4, 32, 32]


def test_pin_errors(tiny_dynamic_model_path, tiny_model_path):
    with pytest.raises(LscInputError, match="not a model input"):
        import_model(tiny_dynamic_model_path, {"nope": (1, 3, 8, 8)})
    with pytest.raises(LscInputError, match="rank"):
        import_model(tiny_dynamic_model_path, {"images": (1, 3, 8)})
    with pytest.raises(LscInputError, match="fixes it to"):
        import_model(tiny_model_path, {"images": (1, 3, 8, 8)})


def test_opset_upgrade_keeps_semantics(tmp_path):
    m11 = tiny_conv_model(opset=11)
    p = tmp_path / "m11.onnx"
    onnx.save(m11, str(p))
    imp = import_model(p)
    assert imp.source_opset == 11 and imp.opset == CANONICAL_OPSET
    x = np.random.default_rng(1).normal(size=(1, 3, 16, 16)).astype(np.float32)
    a = run(tiny_conv_model(opset=11), {"images": x})["out"]
    b = run(imp.model, {"images": x})["out"]
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_external_data(tmp_path):
    m = tiny_conv_model()
    p = tmp_path / "ext.onnx"
    onnx.save(m, str(p), save_as_external_data=True, all_tensors_to_one_file=True,
              location="ext.data", size_threshold=0)
    imp = import_model(p)
    assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in imp.model.graph.initializer)
    (tmp_path / "ext.data").unlink()
    with pytest.raises(LscInputError, match="external data"):
        import_model(p)


@pytest.mark.parametrize("case", ["missing", "dir", "not_onnx", "truncated", "empty",
                                  "missing_init", "opset_low", "opset_high"])
def test_bad_inputs(tmp_path, case):
    p = tmp_path / "m.onnx"
    data = tiny_conv_model().SerializeToString()
    if case == "missing":
        p = tmp_path / "nope.onnx"
        match = "not found"
    elif case == "dir":
        p = tmp_path
        match = "not a file"
    elif case == "not_onnx":
        p.write_text("hello, this is not a protobuf at all\n" * 4)
        match = "not (a valid )?(an )?ONNX"
    elif case == "truncated":
        p.write_bytes(data[: len(data) // 2])
        match = "not (a valid )?(an )?ONNX"
    elif case == "empty":
        p.write_bytes(b"")
        match = "empty"
    elif case == "missing_init":
        m = tiny_conv_model()
        keep = [t for t in m.graph.initializer if t.name != "w2"]
        del m.graph.initializer[:]
        m.graph.initializer.extend(keep)
        onnx.save(m, str(p))
        match = "missing initializer"
    else:
        m = tiny_conv_model(opset=9 if case == "opset_low" else 22)
        onnx.save(m, str(p))
        match = "outside the supported range"
    with pytest.raises(LscInputError, match=match):
        import_model(p)
