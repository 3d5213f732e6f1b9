"""Does the lowered DPU binary run what the partitioner put on the DPU?

The partitioner (lsc.passes.partition) decides devices from the target data on the float
model; the DPU backend decides them again from quantized.onnx's Q/DQ structure and what its
instructions can express. This module compares the two so a disagreement is reported, never
silent:

- per node: a node the partition puts on the DPU that no DPU layer covers (it runs in ONNX
  Runtime inside a CPU subgraph of the xmodel), with the lowering's reason where it gave
  one; and a node the backend runs on the DPU that the partition left on the CPU;
- the number of DPU subgraphs (the partition's vs the xmodel's).

Preconditions: ``partition`` is ``PartitionResult.to_json()`` (report.json ``partition``),
whose node keys are node names (``name@output`` only for duplicate or empty names); the
quantizer keeps node names, so keys are compared by name.
"""

from __future__ import annotations

from lsc.backends.dpu.lowering import Lowered


def compare(partition: dict, low: Lowered) -> dict:
    """→ ``{"partition_agrees": bool, "disagreements": [...], "dpu_subgraphs": {...}}``."""
    node_device = partition.get("node_device", {})
    op_types, backend_dpu = {}, set()
    for seg in low.segments:
        for n in seg.nodes:
            op_types[n.name] = n.op_type
        if seg.device == "DPU":
            for la in seg.layers:
                backend_dpu.update(la.nodes)
    reasons = {f["node"]: f["reason"] for f in low.fallbacks}
    out = []
    for key in sorted(node_device):
        name = key.split("@")[0] if key not in op_types else key
        if name not in op_types:
            continue                                   # not in quantized.onnx (e.g. folded away)
        part_dev = node_device[key]
        back_dev = "DPU" if name in backend_dpu else "CPU"
        if part_dev == back_dev:
            continue
        if back_dev == "CPU":
            reason = reasons.get(name, "no DPU layer covers it: its output is not a quantized 4-D "
                                       "tensor read by DPU layers")
        else:
            reason = "the partition keeps it on the CPU, the quantized model lets the DPU lower it"
        out.append({"node": name, "op_type": op_types[name], "partition": part_dev, "backend": back_dev,
                    "reason": reason})
    n_part = sum(1 for s in partition.get("subgraphs", []) if s.get("device") == "DPU")
    n_back = sum(1 for s in low.segments if s.device == "DPU")
    if n_part != n_back:
        out.append({"node": None, "op_type": None, "partition": n_part, "backend": n_back,
                    "reason": f"{n_part} DPU subgraphs in the partition, {n_back} in the xmodel"})
    return {"partition_agrees": not out, "disagreements": out,
            "dpu_subgraphs": {"partition": n_part, "xmodel": n_back}}
