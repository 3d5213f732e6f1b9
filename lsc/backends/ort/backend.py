"""The reference backend: runs (quantized or float) ONNX models in stock ONNX Runtime.

CPU execution provider, graph optimizations off (``lsc.ir.ort.make_session``), so ORT
executes the QDQ graph as written: QuantizeLinear rounds half to even and saturates,
DequantizeLinear multiplies by the power-of-two scale, every other op runs in float32.
Feeds are checked against the model's inputs (names, dtype, static dims) first; a
mismatch is an ``LscInputError``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from lsc.errors import LscInputError
from lsc.ir.graph import real_inputs
from lsc.ir.ort import make_session

_NP = {onnx.TensorProto.FLOAT: np.float32, onnx.TensorProto.FLOAT16: np.float16,
       onnx.TensorProto.DOUBLE: np.float64, onnx.TensorProto.INT64: np.int64,
       onnx.TensorProto.INT32: np.int32, onnx.TensorProto.INT8: np.int8,
       onnx.TensorProto.UINT8: np.uint8, onnx.TensorProto.BOOL: np.bool_}


@dataclass
class OrtArtifact:
    """A loaded model and its session (built on first use)."""

    model: onnx.ModelProto
    path: Path | None = None
    threads: int = 1
    _session: object = field(default=None, repr=False)

    @property
    def session(self):
        if self._session is None:
            self._session = make_session(self.model, threads=self.threads)
        return self._session

    @property
    def inputs(self) -> list[tuple[str, tuple, int]]:
        return real_inputs(self.model)

    @property
    def output_names(self) -> list[str]:
        return [o.name for o in self.model.graph.output]


def _load(path: str | Path) -> onnx.ModelProto:
    p = Path(path)
    if not p.is_file():
        raise LscInputError(f"model file not found: {p}")
    try:
        return onnx.load(str(p))
    except Exception as e:  # noqa: BLE001 (protobuf raises several types)
        raise LscInputError(f"cannot read ONNX model {p}: {type(e).__name__}") from None


class OrtBackend:
    """``compile(model) -> OrtArtifact`` and ``run(artifact | path | model, feeds)``."""

    name = "ort"

    def __init__(self, threads: int = 1):
        self.threads = threads

    def compile(self, model: onnx.ModelProto | str | Path, cfg: dict | None = None) -> OrtArtifact:
        if isinstance(model, (str, Path)):
            return OrtArtifact(_load(model), Path(model), self.threads)
        return OrtArtifact(model, None, self.threads)

    def run(self, artifact: OrtArtifact | onnx.ModelProto | str | Path,
            feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        art = artifact if isinstance(artifact, OrtArtifact) else self.compile(artifact)
        check_feeds(art.inputs, feeds)
        names = art.output_names
        return dict(zip(names, art.session.run(names, feeds)))


def check_feeds(inputs: list[tuple[str, tuple, int]], feeds: dict[str, np.ndarray]) -> None:
    want = {n for n, _, _ in inputs}
    missing = sorted(want - set(feeds))
    extra = sorted(set(feeds) - want)
    if missing or extra:
        raise LscInputError(f"inputs do not match the model: missing {missing}, unknown {extra}")
    for name, dims, etype in inputs:
        a = feeds[name]
        dt = _NP.get(etype)
        if dt is not None and a.dtype != dt:
            raise LscInputError(f"input {name!r} has dtype {a.dtype}, the model needs "
                                f"{np.dtype(dt).name}")
        if len(dims) != a.ndim or any(d is not None and d > 0 and d != s
                                      for d, s in zip(dims, a.shape)):
            raise LscInputError(f"input {name!r} has shape {a.shape}, the model needs {dims}")
