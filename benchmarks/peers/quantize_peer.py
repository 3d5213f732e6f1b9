"""Quantize an FP32 ONNX model with a peer PTQ tool; runs in the peer venv, never in lsc's.

``benchmarks/bench_selection.py`` starts this file with ``benchmarks/_work/peers-venv/bin/python``
(see benchmarks/peers/README.md) so that lsc's environment never depends on the peers. It
imports neither lsc nor anything of the project.

    python quantize_peer.py --peer quark|quark-adaround|quark-adaquant|nncf|ort \\
        --model FP32.onnx --calib CALIB.npz --out Q.onnx [--ff-iters N]

``CALIB.npz`` holds one array per model input, keyed by the input name, samples along axis 0
(shape (K, C, H, W) for a 1xCxHxW input); sample i is fed as ``array[i:i+1]``, in file order.
Every sample is used (K = the first axis). Prints one JSON line on stdout (and writes it to
``--json-out``):
``{peer, version, config, seconds, calib_count, ops, domains, dpu_legal, dpu_legal_reason}``
where ``seconds`` is the wall
time of the quantization call alone (calibration, statistics, algorithms, QDQ insertion;
imports and saving excluded), ``ops`` / ``domains`` count the node types of the written
model, so the caller can check that it needs no custom operator, and ``dpu_legal`` says
whether its quantization scheme is the DPU's (``dpu_legal``: power-of-two scalar scales, zero
point 0, int8; int32 for a constant bias), with the first reason where not.

Peers (their own documented entry points, defaults unless stated):

- ``quark``: AMD Quark's ONNX ``ModelQuantizer`` with the ``XINT8_QCONFIG`` preset (int8
  symmetric, power-of-two scales, MinMSE calibration for activations and weights, per
  tensor: the Vitis AI DPU scheme) plus ``CLEConfig()`` (cross-layer equalization, on in the
  legacy ``XINT8`` preset and absent from the QConfig preset). The preset emits the standard
  ``QuantizeLinear`` / ``DequantizeLinear`` (``QuantFormat.QDQ``, because activations and
  weights are Int8); no Vitis custom op.
- ``quark-adaround`` / ``quark-adaquant``: the same with Quark's fast finetune, from the
  ``XINT8_ADAROUND_QCONFIG`` / ``XINT8_ADAQUANT_QCONFIG`` presets (``AdaRoundConfig(
  learning_rate=0.1, num_iterations=1000)`` / ``AdaQuantConfig(learning_rate=1e-5,
  num_iterations=3000)``: layer by layer on quantized inputs, still XInt8 power-of-two per
  tensor) + ``CLEConfig()``; ``--ff-iters`` lowers the iterations for 2-core runs (recorded in
  ``config``).
- ``ort``: ONNX Runtime's ``quantize_static`` defaults (QDQ, per tensor, MinMax, QInt8 with
  float scales and asymmetric activations; not DPU-legal); runs in either venv.
- ``nncf``: ``nncf.quantize(model, nncf.Dataset(samples), subset_size=K)``: defaults
  otherwise (preset PERFORMANCE = symmetric int8 weights and activations, per-channel
  weights, float scales, fast bias correction on), standard QDQ.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import math
import random
import sys
import time
from pathlib import Path

import numpy as np
import onnx


def _samples(calib: Path, input_names: list[str]) -> list[dict[str, np.ndarray]]:
    with np.load(calib, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    if sorted(arrays) != sorted(input_names):
        raise SystemExit(f"calibration arrays {sorted(arrays)} != model inputs {input_names}")
    counts = {a.shape[0] for a in arrays.values()}
    if len(counts) != 1:
        raise SystemExit("calibration arrays disagree on the number of samples")
    k = counts.pop()
    return [{n: np.ascontiguousarray(a[i:i + 1]) for n, a in arrays.items()} for i in range(k)]


class _Reader:
    """onnxruntime-style CalibrationDataReader over an in-memory list (rewindable)."""

    def __init__(self, samples):
        self.samples = samples
        self.i = 0

    def get_next(self):
        if self.i >= len(self.samples):
            return None
        self.i += 1
        return self.samples[self.i - 1]

    def rewind(self):
        self.i = 0

    def __len__(self):
        return len(self.samples)


QUARK_PRESETS = {  # peer name -> the amd-quark 0.13 QConfig preset it starts from
    "quark": "XINT8_QCONFIG",
    "quark-adaround": "XINT8_ADAROUND_QCONFIG",
    "quark-adaquant": "XINT8_ADAQUANT_QCONFIG",
}


def _quark(preset: str, model_path: Path, out: Path, samples, exclude: list[str],
           ff_iters: int | None) -> tuple[str, dict]:
    """Quark's ONNX ``ModelQuantizer`` with ``preset`` + ``CLEConfig()``. Quark runs CLE on the
    float model before quantizing and the fast finetune on the quantized model after it (its
    log says so), whatever their order in ``algo_config``; ``ff_iters`` overrides the fast
    finetune's ``NumIterations`` (AdaRound 1000 and AdaQuant 3000 per layer in the presets)."""
    import copy

    import quark
    import quark.onnx as qo
    from quark.onnx import CalibrationDataReader, CLEConfig, ModelQuantizer

    class Reader(_Reader, CalibrationDataReader):
        pass

    cfg = copy.deepcopy(getattr(qo, preset))
    algos = [copy.deepcopy(a) for a in cfg.algo_config]
    for a in algos:
        if ff_iters is not None and hasattr(a, "num_iterations"):
            a.num_iterations = ff_iters
    cfg.algo_config = algos + [CLEConfig()]
    cfg.exclude = list(cfg.exclude) + list(exclude)
    ModelQuantizer(cfg).quantize_model(str(model_path), str(out), Reader(samples))
    version = getattr(quark, "__version__", None) or _dist_version("amd-quark")
    algo_text = [f"{type(a).__name__}({_algo_args(a)})" for a in cfg.algo_config]
    return version, {"preset": preset, "algo_config": algo_text, "exclude": len(exclude),
                     "extra_options": cfg.extra_options}


def _algo_args(a) -> str:
    keys = ("num_iterations", "learning_rate", "batch_size", "num_batches", "early_stop",
            "selective_update", "update_bias", "fixed_seed")
    return ", ".join(f"{k}={getattr(a, k)!r}" for k in keys if hasattr(a, k))


def quantize_ort(model_path: Path, out: Path, samples, exclude: list[str],
                 ff_iters: int | None) -> tuple[str, dict]:
    """ONNX Runtime's ``quantize_static`` with its defaults (QDQ, per-tensor, MinMax,
    activations and weights QInt8, float scales, asymmetric activations)."""
    import onnxruntime
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, quantize_static

    class Reader(_Reader, CalibrationDataReader):
        pass

    quantize_static(str(model_path), str(out), Reader(samples), quant_format=QuantFormat.QDQ,
                    per_channel=False, nodes_to_exclude=list(exclude))
    return onnxruntime.__version__, {
        "call": "quantize_static(model, out, reader, quant_format=QDQ, per_channel=False, "
                "nodes_to_exclude=exclude)", "calibrate_method": "MinMax",
        "activation_type": "QInt8", "weight_type": "QInt8", "exclude": len(exclude)}


def quantize_nncf(model_path: Path, out: Path, samples, exclude: list[str],
                  ff_iters: int | None) -> tuple[str, dict]:
    import nncf

    model = onnx.load(str(model_path))
    scope = nncf.IgnoredScope(names=list(exclude)) if exclude else None
    q = nncf.quantize(model, nncf.Dataset(samples), subset_size=len(samples), ignored_scope=scope)
    onnx.save(q, str(out))
    return nncf.__version__, {"call": "nncf.quantize(model, nncf.Dataset(samples), "
                                      "subset_size=K, ignored_scope=IgnoredScope(names=exclude))",
                              "preset": "default (PERFORMANCE)", "fast_bias_correction": True,
                              "exclude": len(exclude)}


def _scalar(model, name: str):
    from onnx import numpy_helper as nh

    for t in model.graph.initializer:
        if t.name == name:
            return nh.to_array(t)
    for n in model.graph.node:
        if n.op_type == "Constant" and n.output[0] == name:
            return nh.to_array(n.attribute[0].t)
    return None


def dpu_legal(model) -> tuple[bool, str]:
    """Every Q/DQ scale a scalar power of two with a zero point of 0, int8 (int32 for the
    DequantizeLinear of a constant int32 bias) → (True, ""); else the first reason."""
    q = [n for n in model.graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    if not q:
        return False, "no QDQ (float)"
    for n in q:
        s = _scalar(model, n.input[1])
        if s is None:
            return False, f"{n.name}: scale not a constant"
        if s.size != 1:
            return False, "per-channel scales"
        v = float(s.ravel()[0])
        if not (v > 0 and math.log2(v) == round(math.log2(v))):
            return False, "float scales"
        x = _scalar(model, n.input[0]) if n.op_type == "DequantizeLinear" else None
        bias = x is not None and x.dtype == np.int32
        z = _scalar(model, n.input[2]) if len(n.input) > 2 and n.input[2] else None
        if z is None and not bias:
            return False, "uint8 (no zero point)"
        if z is not None and np.any(z != 0):
            return False, "asymmetric (zero point != 0)"
        if z is not None and z.dtype != (np.int32 if bias else np.int8):
            return False, f"{z.dtype} zero point"
    return True, ""


def _dist_version(name: str) -> str:
    from importlib.metadata import version

    return version(name)


PEERS = {**{name: functools.partial(_quark, preset) for name, preset in QUARK_PRESETS.items()},
         "nncf": quantize_nncf, "ort": quantize_ort}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--peer", required=True, choices=sorted(PEERS))
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--calib", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--exclude", type=Path, default=None,
                    help="JSON list of node names to leave in float (the CPU tail)")
    ap.add_argument("--json-out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ff-iters", type=int, default=None,
                    help="quark-adaround / quark-adaquant: NumIterations per layer "
                         "(default: the preset's)")
    a = ap.parse_args(argv)
    random.seed(a.seed)
    np.random.seed(a.seed)
    try:
        import torch  # Quark imports it; seeding keeps any sampling it does repeatable

        torch.manual_seed(a.seed)
    except ImportError:
        pass
    names = [i.name for i in onnx.load(str(a.model), load_external_data=False).graph.input]
    samples = _samples(a.calib, names)
    exclude = json.loads(a.exclude.read_text()) if a.exclude else []
    a.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    version, config = PEERS[a.peer](a.model, a.out, samples, exclude, a.ff_iters)
    seconds = time.perf_counter() - t0
    q = onnx.load(str(a.out))
    ops = collections.Counter(n.op_type for n in q.graph.node)
    domains = collections.Counter(n.domain or "ai.onnx" for n in q.graph.node)
    legal, why = dpu_legal(q)
    text = json.dumps({"peer": a.peer, "version": version, "config": config,
                       "seconds": round(seconds, 3), "calib_count": len(samples),
                       "ops": dict(sorted(ops.items())),
                       "domains": dict(sorted(domains.items())),
                       "dpu_legal": legal, "dpu_legal_reason": why}, default=str)
    print(text)
    if a.json_out:
        a.json_out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
