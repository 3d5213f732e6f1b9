"""Compare the DPU simulator with the ORT reference on the same inputs (``lsc diff``).

Per graph output: max |Δ| (float, and in LSB of the output's fix position where the output is
a DPU-subgraph exit), and the share of exactly equal elements. With ``per_layer``: every DPU
tensor (a Q output in quantized.onnx) compared as int8 — the simulator's value right after
its layer against ORT's QuantizeLinear output — in execution order; the first layer whose
int8 values differ is where the backends diverge.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from lsc.backends.dpu.backend import load_xmodel
from lsc.backends.dpu.feeds import load_inputs
from lsc.backends.dpu.simulator import Simulator
from lsc.errors import LscInputError
from lsc.ir.ort import make_session, with_outputs


@dataclass
class DiffReport:
    n_inputs: int
    outputs: list[dict]
    layers: list[dict] = field(default_factory=list)
    first_divergence: dict | None = None

    @property
    def bit_exact(self) -> bool:
        return all(o["exact_share"] == 1.0 for o in self.outputs)

    def to_json(self) -> dict:
        return {"n_inputs": self.n_inputs, "bit_exact": self.bit_exact, "outputs": self.outputs,
                "layers": self.layers, "first_divergence": self.first_divergence}

    def format(self) -> str:
        lines = [f"diff dpu-simulator vs ort on {self.n_inputs} input(s): "
                 f"{'bit-exact' if self.bit_exact else 'differences found'}"]
        lines.append(f"  {'output':<32} {'max|Δ|':>12} {'max LSB':>8} {'exact':>8}")
        for o in self.outputs:
            lsb = "-" if o["max_lsb"] is None else str(o["max_lsb"])
            lines.append(f"  {o['name']:<32} {o['max_abs']:>12.6g} {lsb:>8} {100 * o['exact_share']:>7.2f}%")
        if self.layers:
            lines.append(f"  {'layer (DPU tensor)':<40} {'kind':<9} {'max LSB':>8} {'exact':>8} {'own LSB':>8}")
            for la in self.layers:
                lines.append(f"  {la['tensor'][:40]:<40} {la['kind']:<9} {la['max_lsb']:>8} "
                             f"{100 * la['exact_share']:>7.2f}% {la['isolated_max_lsb']:>8}")
            lines.append("  (own LSB: the layer run alone on the reference's inputs, i.e. its own rounding)")
        if self.first_divergence:
            d = self.first_divergence
            lines.append(f"  first divergence: layer {d['layer']!r} ({d['kind']}) tensor {d['tensor']!r}, "
                         f"max {d['max_lsb']} LSB")
        elif self.layers:
            lines.append("  no DPU tensor differs")
        return "\n".join(lines)


def _stats(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    if a.shape != b.shape:
        raise LscInputError(f"shape mismatch between backends: {a.shape} vs {b.shape}")
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return float(d.max()) if d.size else 0.0, float((d == 0).mean()) if d.size else 1.0


def compare(qmodel: onnx.ModelProto, xmodel: bytes | str | Path, feeds_list: list[dict],
            per_layer: bool = False) -> DiffReport:
    xm = load_xmodel(xmodel)
    sim = Simulator(xm)
    out_pos = {}
    for sg in xm.subgraphs:
        for e in sg.get("exits", []):
            out_pos[e["name"]] = sim.tensors[e["tensor"]]["fix_pos"]
    order = []
    kinds = {}
    layer_of = {}
    for sg in xm.subgraphs:
        for e in sg.get("entries", []):
            order.append(e["tensor"])
            kinds[e["tensor"]] = ("<entry>", "entry")
        for la in sg.get("layers", []):
            order.append(la["output"])
            kinds[la["output"]] = (la["name"], la["kind"])
            layer_of[la["output"]] = la
    out_names = [v["name"] for v in xm.iomap["outputs"]]
    taps = order if per_layer else []
    sess = make_session(with_outputs(qmodel, taps) if taps else qmodel)
    agg_out = {n: [0.0, 0.0, 0] for n in out_names}
    agg_layer = {t: [0, 0.0, 0, 0] for t in taps}
    for feeds in feeds_list:
        cap: dict = {} if per_layer else None
        got = sim.run(feeds, capture=cap)
        ref = dict(zip(out_names + taps, sess.run(out_names + taps, feeds)))
        for n in out_names:
            mx, ex = _stats(got[n], ref[n])
            a = agg_out[n]
            a[0], a[1], a[2] = max(a[0], mx), a[1] + ex, a[2] + 1
        for t in taps:
            r = ref[t][0].transpose(1, 2, 0)
            mx, ex = _stats(cap[t], r)
            a = agg_layer[t]
            a[0], a[1], a[2] = max(a[0], int(mx)), a[1] + ex, a[2] + 1
            if t in layer_of:
                la = layer_of[t]
                own = sim.run_layer(la, {i: ref[i][0].transpose(1, 2, 0) for i in la["inputs"]})
                a[3] = max(a[3], int(_stats(own, r)[0]))
    outputs = []
    for n in out_names:
        mx, ex, k = agg_out[n]
        lsb = None if n not in out_pos else int(round(mx * 2.0 ** out_pos[n]))
        outputs.append({"name": n, "max_abs": mx, "max_lsb": lsb, "exact_share": ex / max(k, 1)})
    layers, first = [], None
    for t in taps:
        mx, ex, k, iso = agg_layer[t]
        la = {"tensor": t, "layer": kinds[t][0], "kind": kinds[t][1], "max_lsb": mx, "exact_share": ex / max(k, 1),
              "isolated_max_lsb": iso}
        layers.append(la)
        if first is None and mx > 0:
            first = la
    return DiffReport(len(feeds_list), outputs, layers, first)


def diff_backends(out_dir: str | Path, inputs: str | Path | None = None, n: int = 4,
                  per_layer: bool = False, seed: int = 0) -> DiffReport:
    """Run the simulator and ORT on ``OUT_DIR/model.xmodel`` and ``OUT_DIR/quantized.onnx``."""
    out_dir = Path(out_dir)
    qpath, xpath = out_dir / "quantized.onnx", out_dir / "model.xmodel"
    for p in (qpath, xpath):
        if not p.is_file():
            raise LscInputError(f"{p} not found (run lsc compile first)")
    try:
        qmodel = onnx.load(str(qpath))
    except Exception as exc:                      # noqa: BLE001 - any protobuf failure is bad input
        raise LscInputError(f"cannot load {qpath}: {type(exc).__name__}") from exc
    xm = load_xmodel(xpath)
    specs = xm.iomap["inputs"]
    feeds_list = load_inputs(inputs, specs, n, seed)
    return compare(qmodel, xpath, feeds_list, per_layer)
