"""The semantics-preserving passes on exported models: tiny dynamic YOLOv8-seg, MobileNetV3."""

from __future__ import annotations

import collections

import onnx
import pytest

from equivalence import assert_equivalent, copy_model
from lsc.compiler.importer import import_model
from lsc.passes.base import PassContext, PassManager
from lsc.passes.canonicalize_activations import CanonicalizeActivations
from lsc.passes.constant_folding import FoldConstants
from lsc.passes.dead_code import EliminateDeadCode
from lsc.passes.fold_batchnorm import FoldBatchNorm
from lsc.passes.fold_shapes import FoldShapes
from lsc.passes.remove_identity import RemoveIdentity

export = pytest.importorskip("lsc.models.export")

SHAPE_OPS = {"Shape", "Gather", "Range", "Expand", "ConstantOfShape", "Unsqueeze"}


def front_half(path, shapes):
    imported = import_model(path, shapes).model
    pm = PassManager([FoldShapes(), FoldConstants(), RemoveIdentity(), FoldBatchNorm(),
                      CanonicalizeActivations(), EliminateDeadCode()], check=True)
    out = pm.run(copy_model(imported), PassContext(debug=True))
    return imported, out, {r.name: r for r in pm.records}


def ops(model: onnx.ModelProto) -> collections.Counter:
    return collections.Counter(n.op_type for n in model.graph.node)


@pytest.fixture(scope="module")
def yolo_dynamic(tmp_path_factory):
    path = tmp_path_factory.mktemp("yolo") / "tiny_dyn.onnx"
    export.export_yolov8_seg(str(path), "n", imgsz=64, nc=2, width=0.0625, dynamic=True, seed=0)
    return front_half(path, {"images": (1, 3, 64, 64)})


def test_yolo_dynamic_export_shape_arithmetic_and_bn_gone(yolo_dynamic):
    imported, out, records = yolo_dynamic
    before, after = ops(imported), ops(out)
    assert SHAPE_OPS <= set(before) and before["BatchNormalization"] > 0  # the export has work
    assert not SHAPE_OPS & set(after), after
    assert "BatchNormalization" not in after and "Constant" not in after
    assert records["fold-batchnorm"].changes == before["BatchNormalization"]
    assert all(r.converged for r in records.values())
    assert [o.name for o in out.graph.output] == ["output0", "output1"]


def test_yolo_dynamic_export_equivalent(yolo_dynamic):
    imported, out, _ = yolo_dynamic
    # image-like inputs: BN folding reassociates float math; on N(0,1) inputs the tiny random
    # network amplifies that past rtol 1e-4 on near-zero outputs (real inputs are in [0, 1])
    assert_equivalent(imported, out, seeds=(0, 1), image=True)


@pytest.fixture(scope="module")
def mobilenet(tmp_path_factory):
    path = tmp_path_factory.mktemp("mnv3") / "mnv3.onnx"
    export.export_mobilenetv3(str(path), imgsz=64, opset=11)
    return front_half(path, {})


def test_mobilenetv3_hardswish_canonicalized_gates_kept(mobilenet):
    imported, out, records = mobilenet
    before, after = ops(imported), ops(out)
    rules = records["canonicalize-activations"].stats["rules"]
    swishes = rules["hardswish-product"] + rules["hardswish-hardsigmoid"]
    assert swishes > 0 and after["HardSwish"] == swishes
    assert "Clip" not in after and "Div" not in after  # every x*clip(x+3,0,6)/6 is gone
    assert after["HardSigmoid"] == before["HardSigmoid"] > 0  # SE gates stay HardSigmoid
    assert "BatchNormalization" not in after
    assert_equivalent(imported, out, seeds=(0, 1), image=True)
