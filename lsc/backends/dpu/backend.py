"""XmodelCompiler: quantized.onnx → model.xmodel (+ report) and running an xmodel in the simulator.

compile: lower (lowering.py) → concat addressing (memory_plan.concat_views) → tile each
layer into instructions (tiling.py) → static memory plan with liveness reuse → resolve
addresses → serialize (container.py). run: validate (container.read) → Simulator.run.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from pathlib import Path

import numpy as np
import onnx

from lsc.backends.dpu import agreement, container, cycle_model, hazards, isa, lowering, memory_plan
from lsc.backends.dpu.arch import Arch, arch_from_data
from lsc.backends.dpu.layers import ActLayer, ConvLayer, DwConvLayer, Layer
from lsc.backends.dpu.simulator import Simulator
from lsc.backends.dpu.target import Target, load_target
from lsc.backends.dpu.tiling import Tiler
from lsc.errors import LscInputError
from lsc.ir.partition import PartitionResult

ROUNDING_CODES = {"dpu": 0, "even": 1}
SCHEDULES = {"overlapped": True, "serial": False}     # Tiler double_buffer (docs/isa.md)


class XmodelCompiler:
    """quantized.onnx → model.xmodel bytes and its report section (the DPU plug-in, lsc.backends.dpu.plugin, wraps it)."""

    name = "dpu"

    def __init__(self, arch: Arch | None = None, target: Target | None = None):
        """``target`` (default: the one ``arch`` names, else B4096) supplies the rule table the
        lowering consults without a partition; ``arch`` (default: the target's) the banks and
        parallelism."""
        self.target = target or _target_named(arch.name if arch is not None else None)
        self.arch = arch or arch_from_data(self.target.data, self.target.name)

    def compile(self, quantized_model: onnx.ModelProto, partition: PartitionResult | dict | None = None,
                cfg: dict | None = None) -> tuple[bytes, dict]:
        """→ (xmodel bytes, report dict for report.json ``backends.dpu``).

        cfg keys: ``rounding`` "dpu" (DPU_ROUND, default) or "even" (half to even, ORT's
        QuantizeLinear); ``hardswish`` "dpu" (relu6(x+3)·2731/2^14, default) or "exact"
        (exact /6, the reference's arithmetic); ``clock_mhz``, ``ddr_gbps`` (cycle-model overrides);
        ``schedule`` "overlapped" (double-buffered tiles, default) or "serial". With ``partition``
        (a ``PartitionResult``; report.json's dict form is read back with ``from_json``) the
        lowering lowers its DPU nodes and nothing else: one it cannot lower is an
        LscInternalError, and ``dpu_subgraphs`` reports both counts (equal, checked by
        agreement.check). Without one the Q/DQ structure proposes the layers and the target's
        rule table decides (refusals are ``fallbacks``).
        """
        cfg = dict(cfg or {})
        rounding = cfg.get("rounding", "dpu")
        if rounding not in ROUNDING_CODES:
            raise LscInputError(f"rounding must be one of {sorted(ROUNDING_CODES)}, got {rounding!r}")
        hswish = cfg.get("hardswish", "dpu")
        if hswish not in ("dpu", "exact"):
            raise LscInputError(f"hardswish must be 'dpu' or 'exact', got {hswish!r}")
        if isinstance(partition, dict):
            partition = PartitionResult.from_json(partition)
        low = lowering.lower(quantized_model, partition, self.target.data)
        if hswish == "exact":
            for seg in low.segments:
                seg.layers = [_exact_hard_act(la) for la in seg.layers]
        layers = [la for s in low.segments for la in s.layers]
        views = memory_plan.concat_views(low.tensors, layers)
        schedule = cfg.get("schedule", "overlapped")
        if schedule not in SCHEDULES:
            raise LscInputError(f"schedule must be one of {sorted(SCHEDULES)}, got {schedule!r}")
        tiler = Tiler(self.arch, low.tensors, views, ROUNDING_CODES[rounding], SCHEDULES[schedule])
        sg_json, cpu_blob, lid = [], b"", 0
        layer_names = {}
        for seg in low.segments:
            if seg.device == "CPU":
                raw = seg.model.SerializeToString(deterministic=True)
                sg_json.append({"order": len(sg_json), "name": f"cpu_{seg.index}", "device": "CPU",
                                "nodes": [n.name for n in seg.nodes], "inputs": seg.inputs,
                                "outputs": seg.outputs, "onnx_offset": len(cpu_blob), "onnx_size": len(raw)})
                cpu_blob += raw
                continue
            start = len(tiler.instrs)
            ljson = []
            for la in seg.layers:
                first = len(tiler.instrs)
                tiler.layer(lid, la)
                layer_names[lid] = la.name
                ljson.append({"id": lid, "name": la.name, "kind": la.kind, "nodes": la.nodes, "inputs": la.inputs,
                              "output": la.output, "first_instr": first, "n_instr": len(tiler.instrs) - first})
                lid += 1
            tiler.end()
            sg_json.append({"order": len(sg_json), "name": f"dpu_{seg.index}", "device": "DPU",
                            "instr_start": start, "instr_count": len(tiler.instrs) - start, "layers": ljson,
                            "entries": [{"name": f, "tensor": t} for f, t in seg.entries],
                            "exits": [_exit_json(t, n, low.exit_shapes) for t, n in seg.exits]})
        if lid >= 1 << 16:
            raise LscInputError(f"{lid} DPU layers exceed the 16-bit layer id")
        io_roots = sorted({views[e["tensor"]].root for sg in sg_json if sg["device"] == "DPU"
                           for e in sg["entries"] + sg["exits"]})
        n_bytes = len(tiler.instrs) * isa.INSTR_BYTES
        pl = memory_plan.plan(n_bytes, low.tensors, views, layers, io_roots, tiler.refs)
        memory_plan.resolve(tiler.instrs, tiler.refs, pl)
        hazards.assign_tokens(tiler.instrs)
        instr_bytes = isa.encode_stream(tiler.instrs)
        arch = self.arch.with_overrides(cfg.get("clock_mhz"), cfg.get("ddr_gbps"))
        est = cycle_model.estimate(tiler.instrs, layer_names, arch)
        meta = {"format": "lsc-xmodel", "target": self.arch.name, "rounding": rounding, "hardswish": hswish,
                "banks": {"fmap": self.arch.fmap_bank_bytes, "wgt": self.arch.wgt_bank_bytes,
                          "bias": self.arch.bias_bank_bytes, "dw_wgt": self.arch.dw_wgt_bytes},
                "timing": arch.timing(), "schedule": schedule,
                "parallelism": {"pp": self.arch.pixel_parallel, "icp": self.arch.icp, "ocp": self.arch.ocp},
                "source_sha256": hashlib.sha256(quantized_model.SerializeToString(deterministic=True)).hexdigest(),
                "fallbacks": low.fallbacks, "partition_recorded": partition is not None}
        iomap = {"inputs": [{"name": v["name"], "shape": [int(d or 0) for d in v["shape"]], "dtype": v["dtype"]}
                 for v in low.graph_inputs],
                 "outputs": [{"name": v["name"], "shape": [int(d or 0) for d in v["shape"]], "dtype": v["dtype"]}
                             for v in low.graph_outputs],
                 "dpu_tensors": [{"tensor": e["tensor"], "name": e["name"], "direction": d,
                                  "fix_pos": low.tensors[e["tensor"]].pos, "subgraph": sg["order"]}
                                 for sg in sg_json if sg["device"] == "DPU"
                                 for d, key in (("in", "entries"), ("out", "exits")) for e in sg[key]]}
        blob = container.write({"META": meta, "SUBGRAPHS": sg_json, "INSTR": instr_bytes, "PARAMS": pl.param_blob,
                                "MEMPLAN": pl.to_json(), "IOMAP": iomap, "CPU_ONNX": cpu_blob})
        counts = Counter(i.op for i in tiler.instrs)
        report = {
            "xmodel_bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest(),
            "instruction_count": len(tiler.instrs), "instructions_by_op": dict(sorted(counts.items())),
            "subgraphs": [{"name": s["name"], "device": s["device"], "order": s["order"],
                           "layers": len(s.get("layers", [])), "nodes": len(s.get("nodes", []))} for s in sg_json],
            "dpu_layers": lid, "fallbacks": low.fallbacks,
            "memory": {"regions": pl.to_json()["regions"], "arena_bytes": pl.arena_size,
                       "peak_workspace_bytes": pl.regions["WORK"][1], "sum_activation_bytes": pl.sum_activations,
                       "param_bytes": len(pl.param_blob), "tensors": pl.tensors},
            "estimated_latency": est.to_json(), "rounding": rounding, "hardswish": hswish, "schedule": schedule,
        }
        if partition is not None:
            report["dpu_subgraphs"] = agreement.check(partition, low)
        return blob, report

    def run(self, xmodel: bytes, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return Simulator(container.read(xmodel)).run(feeds)


def _exit_json(tensor: str, name: str, shapes: dict[str, list[int]]) -> dict:
    """A DPU exit; ``shape`` only where the float tensor is not 4-D ([1, C, L] or [1, C])."""
    e = {"name": name, "tensor": tensor, "raw": name == tensor}
    if name in shapes:
        e["shape"] = shapes[name]
    return e


def _target_named(name: str | None) -> Target:
    try:
        return load_target(name) if name else load_target()
    except LscInputError:
        return load_target()


def _exact_hard_act(la: Layer) -> Layer:
    """``hardswish="exact"``: a conv / deconv / ACT hard activation with the exact division
    (codes 6 / 7), where its accumulator position allows it (docs/isa.md)."""
    if isinstance(la, DwConvLayer) or not isinstance(la, (ConvLayer, ActLayer)) or not la.act.is_hard \
            or la.spelled:
        return la
    cut = la.cut if isinstance(la, ConvLayer) else la.shift_cut
    if cut + la.act_pos > 28:
        raise LscInputError(f"layer {la.name!r}: exact hard-swish needs shift_cut + pos <= 28")
    return la.with_(act=la.act.exact())


def load_xmodel(path_or_bytes) -> container.XModel:
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)):
        return container.read(bytes(path_or_bytes))
    p = Path(path_or_bytes)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LscInputError(f"cannot read {p}: {exc.strerror}") from exc
    return container.read(data)


def run_xmodel(path_or_bytes, feeds: dict[str, np.ndarray], hook=None) -> dict[str, np.ndarray]:
    """Validate and simulate an xmodel on ``feeds``; returns every graph output by name."""
    return Simulator(load_xmodel(path_or_bytes)).run(feeds, hook=hook)
