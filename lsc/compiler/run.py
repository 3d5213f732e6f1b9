"""`lsc run`: execute a compiled artifact on input files with the chosen backend.

ARTIFACT is a ``model.xmodel`` (DPU simulator), an ``.onnx`` file (ONNX Runtime: the
quantized reference or any float model), or a compile OUT_DIR, from which ``--backend``
picks ``model.xmodel`` (dpu), ``quantized.onnx`` (ort) or ``optimized.onnx`` (fp32).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lsc.errors import LscInputError

BACKENDS = ("dpu", "ort", "fp32")
_OUT_DIR_FILES = {"dpu": "model.xmodel", "ort": "quantized.onnx", "fp32": "optimized.onnx"}


def resolve_artifact(artifact: Path, backend: str | None) -> tuple[str, Path]:
    """(backend, file) for ARTIFACT and ``--backend``; rejects mismatched pairs."""
    artifact = Path(artifact)
    if not artifact.exists():
        raise LscInputError(f"artifact not found: {artifact}")
    if artifact.is_dir():
        backend = backend or "dpu"
        path = artifact / _OUT_DIR_FILES[backend]
        if not path.is_file():
            raise LscInputError(f"{artifact} holds no {_OUT_DIR_FILES[backend]} "
                                f"(is it an lsc compile output directory?)")
        return backend, path
    if artifact.suffix == ".xmodel":
        if backend not in (None, "dpu"):
            raise LscInputError(f"--backend {backend} runs ONNX artifacts; {artifact.name} is a "
                                f"DPU binary (use --backend dpu)")
        return "dpu", artifact
    if artifact.suffix == ".onnx":
        if backend == "dpu":
            raise LscInputError(f"--backend dpu runs model.xmodel; {artifact.name} is ONNX "
                                f"(use --backend ort or fp32)")
        return backend or "ort", artifact
    raise LscInputError(f"{artifact}: expected a .xmodel, an .onnx or a compile output directory")


def _input_specs(backend: str, path: Path) -> list[dict]:
    if backend == "dpu":
        from lsc.backends.dpu.backend import load_xmodel

        return load_xmodel(path).iomap["inputs"]
    from lsc.backends.ort.backend import OrtBackend

    art = OrtBackend().compile(path)
    return [{"name": n, "shape": list(s), "dtype": t} for n, s, t in art.inputs]


def run_artifact(artifact: Path, inputs: list[Path], backend: str | None = None
                 ) -> tuple[str, Path, list[dict[str, np.ndarray]]]:
    """Run every input file (images, .npy, .npz; stacks give several feeds) → outputs each."""
    from lsc.backends.dpu.feeds import load_inputs

    backend, path = resolve_artifact(artifact, backend)
    if not inputs:
        raise LscInputError("give at least one --input FILE")
    specs = _input_specs(backend, path)
    feeds: list[dict[str, np.ndarray]] = []
    for f in inputs:
        feeds.extend(load_inputs(Path(f), specs, n=1 << 20))
    if backend == "dpu":
        from lsc.backends.dpu.backend import Simulator, load_xmodel

        sim = Simulator(load_xmodel(path))
        return backend, path, [sim.run(feed) for feed in feeds]
    from lsc.backends.ort.backend import OrtBackend

    ort_backend = OrtBackend()
    art = ort_backend.compile(path)
    return backend, path, [ort_backend.run(art, feed) for feed in feeds]


def save_outputs(path: Path, results: list[dict[str, np.ndarray]]) -> None:
    """One .npz: each output name, stacked over the inputs along a new first axis."""
    import io

    from lsc.compiler.outdir import write_bytes_atomic

    if not results:
        raise LscInputError("nothing to save")
    stacked = {name: np.stack([r[name] for r in results]) for name in results[0]}
    buf = io.BytesIO()
    np.savez(buf, **stacked)
    write_bytes_atomic(Path(path), buf.getvalue())


def format_outputs(results: list[dict[str, np.ndarray]]) -> str:
    lines = []
    for i, r in enumerate(results):
        for name, a in r.items():
            af = a.astype(np.float64)
            lines.append(f"input {i}: {name} {a.dtype} {list(a.shape)}  min {af.min():.6g}  "
                         f"max {af.max():.6g}  mean {af.mean():.6g}")
    return "\n".join(lines)
