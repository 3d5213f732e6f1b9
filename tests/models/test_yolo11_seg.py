"""YOLO11n-seg (lsc.models.yolo11_seg): what ultralytics' yolo11n-seg has and what its
``yolo export format=onnx`` writes (checked: the parameter count of the yaml's summary line,
2,876,848 with nc=80; static input, opset 17, BatchNorm fused, output0 (1, 4+nc+32, A) and
output1 (1, 32, H/4, W/4), the C2PSA attention ops and their ultralytics node names, the
DWConv class towers), and its partition with and without attention-to-projection."""

from __future__ import annotations

import collections

import onnx
import pytest

from lsc.ir.partition import Device, Position
from lsc.models.export import export_yolo11_seg
from lsc.models.yolo11_seg import build_yolo11_seg
from lsc.passes.base import PassContext, PassManager, build_pipeline, infer_shapes
from lsc.passes.partition import partition
from lsc.passes.pipeline import DEFAULT_PASSES

ATTN = "/model.10/m/m.0/attn/"
ATTN_CPU_OPS = {"MatMul", "Softmax", "Transpose", "Split"}


@pytest.fixture(scope="module")
def y160(tmp_path_factory):
    path = tmp_path_factory.mktemp("y11") / "yolo11n-seg-160.onnx"
    return path, export_yolo11_seg(path, imgsz=160)


def test_parameter_count_matches_ultralytics():
    model = build_yolo11_seg("n", calib_size=64)
    assert sum(p.numel() for p in model.parameters()) == 2_876_848


def test_export_is_what_ultralytics_writes(y160):
    _, m = y160
    assert m.opset_import[0].version == 17
    ins = {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim] for i in m.graph.input}
    outs = {o.name: [d.dim_value for d in o.type.tensor_type.shape.dim] for o in m.graph.output}
    assert ins == {"images": [1, 3, 160, 160]}
    assert outs == {"output0": [1, 116, 20 * 20 + 10 * 10 + 5 * 5], "output1": [1, 32, 40, 40]}
    ops = collections.Counter(n.op_type for n in m.graph.node)
    assert "BatchNormalization" not in ops and ops["Conv"] == 100 and ops["ConvTranspose"] == 1
    assert set(ops) <= {"Conv", "ConvTranspose", "Sigmoid", "Mul", "Add", "Sub", "Div", "Concat", "Split",
                        "Reshape", "Transpose", "MatMul", "Softmax", "MaxPool", "Resize", "Constant"}
    names = {n.name: n for n in m.graph.node}
    for op in ("MatMul", "MatMul_1", "Softmax", "Transpose", "Transpose_1", "Split"):
        assert ATTN + op in names
    assert ops["MatMul"] == 2 and ops["Softmax"] == 2          # attention + DFL
    dw = [n for n in m.graph.node if n.name.startswith("/model.23/cv3.") and n.op_type == "Conv"
          and any(a.name == "group" and a.i > 1 for a in n.attribute)]
    assert len(dw) == 6                                        # two DWConv per level


def test_partition_with_and_without_the_attention_rewrite(y160):
    """Default pipeline (no fidelity source: plain SiLU → HardSwish), the rewrite forced on vs
    skipped: the attention leaves the CPU list and its two extra DPU subgraphs go."""
    _, m = y160
    results = {}
    for label, names, opts in (
            ("with", DEFAULT_PASSES, {"attention_projection_min_cosine": -1.0}),
            ("without", [n for n in DEFAULT_PASSES if n != "attention-to-projection"], {})):
        from lsc.backends import registry

        oracle = registry.get("dpu").oracle(None)
        manager = PassManager(build_pipeline(names))
        out = manager.run(m, PassContext(oracle=oracle, options=opts))
        results[label] = (partition(infer_shapes(out), oracle), manager)
    with_, without = results["with"][0], results["without"][0]
    mid = lambda p: {f.node for f in p.fallbacks if f.position == Position.MID}  # noqa: E731
    attn_without = {n for n in mid(without) if n.startswith(ATTN)}
    assert {f.op_type for f in without.fallbacks if f.node in attn_without} >= ATTN_CPU_OPS
    assert not any(n.startswith(ATTN) or n.startswith("attention-to-projection/") for n in mid(with_))
    assert with_.count(Device.DPU) == without.count(Device.DPU) - 2
    rec = next(r for r in results["with"][1].records if r.name == "attention-to-projection")
    s = rec.stats
    assert s["applied"] and set(s["branch_fidelity"]["holdout"]) == {
        "output0[box]", "output0[cls]", "output0[mask_coef]", "output1[proto]"}
    assert s["task"]["holdout"]["images"] == 8 and "agreement_f1" in s["task"]["holdout"]


def test_compiles_at_160(y160, tmp_path):
    """The whole model through `lsc compile` (default passes and threshold): either the
    attention is replaced (and off the CPU) or the fallback report names it with the fidelity."""
    from lsc.compiler.config import CompileOptions
    from lsc.compiler.driver import compile_model

    path, _ = y160
    lines: list[str] = []
    res = compile_model(CompileOptions(model=path, out_dir=tmp_path / "out", calib_pool=4, calib_size=2,
                                       reconstruct=False),     # the partition, not the weights
                        log=lines.append)
    rep = res.report
    rec = next(p for p in rep["passes"] if p["name"] == "attention-to-projection")
    mids = [f for f in rep["partition"]["fallbacks"] if f["position"] == "mid"]
    if rec["stats"]["applied"]:
        assert not any(f["node"].startswith(ATTN) for f in mids)
    else:
        assert {f["op_type"] for f in mids if f["node"].startswith(ATTN)} >= ATTN_CPU_OPS
        text = " ".join("\n".join(lines).split())
        assert "attention /model.10/m/m.0/attn stays on the CPU" in text and "min branch cosine" in text
    assert (tmp_path / "out" / "model.xmodel").exists()


@pytest.mark.heavy
def test_partition_at_640(tmp_path):
    """At 640 (measured; docs/passes.md): the same comparison on the full-size export."""
    m = export_yolo11_seg(tmp_path / "yolo11n-seg.onnx", imgsz=640)
    test_partition_with_and_without_the_attention_rewrite((None, m))
