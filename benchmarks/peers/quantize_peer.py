"""Quantize an FP32 ONNX model with a peer PTQ tool; runs in the peer venv, never in lsc's.

``benchmarks/bench_selection.py`` starts this file with ``benchmarks/_work/peers-venv/bin/python``
(see benchmarks/peers/README.md) so that lsc's environment never depends on the peers. It
imports neither lsc nor anything of the project.

    python quantize_peer.py --peer quark|nncf --model FP32.onnx --calib CALIB.npz --out Q.onnx

``CALIB.npz`` holds one array per model input, keyed by the input name, samples along axis 0
(shape (K, C, H, W) for a 1xCxHxW input); sample i is fed as ``array[i:i+1]``, in file order.
Every sample is used (K = the first axis). Prints one JSON line on stdout (and writes it to
``--json-out``):
``{peer, version, config, seconds, calib_count, ops, domains}`` where ``seconds`` is the wall
time of the quantization call alone (calibration, statistics, algorithms, QDQ insertion;
imports and saving excluded) and ``ops`` / ``domains`` count the node types of the written
model, so the caller can check that it needs no custom operator.

Peers (their own documented entry points, defaults unless stated):

- ``quark``: AMD Quark's ONNX ``ModelQuantizer`` with the ``XINT8_QCONFIG`` preset (int8
  symmetric, power-of-two scales, MinMSE calibration for activations and weights, per
  tensor: the Vitis AI DPU scheme) plus ``CLEConfig()`` (cross-layer equalization, on in the
  legacy ``XINT8`` preset and absent from the QConfig preset). The preset emits the standard
  ``QuantizeLinear`` / ``DequantizeLinear`` (``QuantFormat.QDQ``, because activations and
  weights are Int8); no Vitis custom op.
- ``nncf``: ``nncf.quantize(model, nncf.Dataset(samples), subset_size=K)``: defaults
  otherwise (preset PERFORMANCE = symmetric int8 weights and activations, per-channel
  weights, float scales, fast bias correction on), standard QDQ.
"""

from __future__ import annotations

import argparse
import collections
import json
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


def quantize_quark(model_path: Path, out: Path, samples, exclude: list[str]) -> tuple[str, dict]:
    import copy

    import quark
    from quark.onnx import XINT8_QCONFIG, CalibrationDataReader, CLEConfig, ModelQuantizer

    class Reader(_Reader, CalibrationDataReader):
        pass

    cfg = copy.deepcopy(XINT8_QCONFIG)
    cfg.algo_config = list(cfg.algo_config) + [CLEConfig()]
    cfg.exclude = list(cfg.exclude) + list(exclude)
    ModelQuantizer(cfg).quantize_model(str(model_path), str(out), Reader(samples))
    version = getattr(quark, "__version__", None) or _dist_version("amd-quark")
    return version, {"preset": "XINT8_QCONFIG", "algo_config": ["CLEConfig()"],
                     "exclude": len(exclude), "extra_options": cfg.extra_options}


def quantize_nncf(model_path: Path, out: Path, samples, exclude: list[str]) -> tuple[str, dict]:
    import nncf

    model = onnx.load(str(model_path))
    scope = nncf.IgnoredScope(names=list(exclude)) if exclude else None
    q = nncf.quantize(model, nncf.Dataset(samples), subset_size=len(samples), ignored_scope=scope)
    onnx.save(q, str(out))
    return nncf.__version__, {"call": "nncf.quantize(model, nncf.Dataset(samples), "
                                      "subset_size=K, ignored_scope=IgnoredScope(names=exclude))",
                              "preset": "default (PERFORMANCE)", "fast_bias_correction": True,
                              "exclude": len(exclude)}


def _dist_version(name: str) -> str:
    from importlib.metadata import version

    return version(name)


PEERS = {"quark": quantize_quark, "nncf": quantize_nncf}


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
    version, config = PEERS[a.peer](a.model, a.out, samples, exclude)
    seconds = time.perf_counter() - t0
    q = onnx.load(str(a.out))
    ops = collections.Counter(n.op_type for n in q.graph.node)
    domains = collections.Counter(n.domain or "ai.onnx" for n in q.graph.node)
    text = json.dumps({"peer": a.peer, "version": version, "config": config,
                       "seconds": round(seconds, 3), "calib_count": len(samples),
                       "ops": dict(sorted(ops.items())),
                       "domains": dict(sorted(domains.items()))}, default=str)
    print(text)
    if a.json_out:
        a.json_out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
