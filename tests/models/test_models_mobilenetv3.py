"""MobileNetV3-small-style detector: opset-11 export form, ORT equivalence, seeded init."""

from __future__ import annotations

import hashlib
from collections import Counter

import numpy as np
import pytest
import torch
from torch import nn

from lsc.errors import LscInputError
from lsc.ir.graph import producers
from lsc.ir.ort import make_session
from lsc.models.export import export_mobilenetv3
from lsc.models.init import single_thread
from lsc.models.mobilenetv3 import SEHardSigmoid, build_mobilenetv3

SMALL = dict(scale=0.25)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    with single_thread():
        yield


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("mbv3") / "mb.onnx"
    with single_thread():
        model = export_mobilenetv3(path, imgsz=64, **SMALL)
    return path, model


def test_opset11_export_spells_hardswish_and_hardsigmoid(exported):
    _, model = exported
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [11]
    counts = Counter(n.op_type for n in model.graph.node)
    # hardswish: stem, expand + depthwise in the 8 hardswish blocks, last conv = 18
    assert counts["Clip"] == 18 and counts["Div"] == 18
    assert counts["HardSigmoid"] == 9                     # one per SE block
    assert counts["HardSwish"] == 0 and counts["BatchNormalization"] > 30
    prods = producers(model.graph)
    for node in model.graph.node:
        if node.op_type == "Clip":                          # x * clip(x + 3, 0, 6) / 6
            add = prods[node.input[0]]
            assert add.op_type == "Add"
        if node.op_type == "HardSigmoid":
            attrs = {a.name: a.f for a in node.attribute}
            assert attrs["alpha"] == pytest.approx(1 / 6) and attrs.get("beta", 0.5) == pytest.approx(0.5)


def test_export_matches_torch_and_is_deterministic(exported, tmp_path):
    path, model = exported
    sess = make_session(str(path))
    assert [i.name for i in sess.get_inputs()] == ["images"]
    assert sess.get_outputs()[0].name == "maps" and sess.get_outputs()[0].shape == [1, 1, 4, 4]
    module = build_mobilenetv3(**SMALL)
    x = np.random.default_rng(0).random((1, 3, 64, 64), dtype=np.float32)
    got = sess.run(None, {"images": x})[0]
    with torch.no_grad():
        ref = module(torch.from_numpy(x)).numpy()
    assert got.shape == ref.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)
    again = tmp_path / "again.onnx"
    export_mobilenetv3(again, imgsz=64, **SMALL)
    assert hashlib.sha256(again.read_bytes()).hexdigest() == hashlib.sha256(path.read_bytes()).hexdigest()


def test_full_width_model_structure_and_sane_outputs():
    model = build_mobilenetv3()
    assert sum(isinstance(m, SEHardSigmoid) for m in model.modules()) == 9
    assert sum(isinstance(m, nn.Conv2d) and m.groups > 1 for m in model.modules()) == 11
    for bn in (m for m in model.modules() if isinstance(m, nn.BatchNorm2d)):
        assert not torch.allclose(bn.running_var, torch.ones_like(bn.running_var))
    x = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        maps = model(x)
    assert maps.shape == (1, 1, 14, 14)
    assert 0.01 < float(maps.std()) and 0.0 < float(maps.mean()) < 1.0


def test_bad_arguments(tmp_path):
    with pytest.raises(LscInputError, match="scale"):
        build_mobilenetv3(scale=0)
    with pytest.raises(LscInputError, match="multiples of 32"):
        export_mobilenetv3(tmp_path / "x.onnx", imgsz=100)
