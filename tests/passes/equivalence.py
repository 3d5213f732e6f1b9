"""ORT equivalence check for semantics-preserving transformations (import from any test).

``assert_equivalent(original, transformed)`` runs both models in ONNX Runtime with graph
optimizations off on seeded random inputs and requires the SAME set of graph outputs, each
with equal shape and dtype and values within rtol 1e-4 / atol 1e-5 (integer and bool outputs
exactly).

Usage from this directory: ``from equivalence import assert_equivalent``; from elsewhere
(run via ``python -m pytest``): ``from tests.passes.equivalence import assert_equivalent``.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper

from lsc.ir.ort import make_session

RTOL = 1e-4
ATOL = 1e-5


def _input_shape(vi: onnx.ValueInfoProto, dims: dict[str, int] | None) -> tuple[int, ...]:
    shape = []
    for d in vi.type.tensor_type.shape.dim:
        if d.HasField("dim_value") and d.dim_value > 0:
            shape.append(d.dim_value)
        elif dims and d.dim_param in dims:
            shape.append(dims[d.dim_param])
        else:
            raise ValueError(f"input {vi.name!r} has a dynamic dim {d.dim_param or '?'}: "
                             f"pass dims={{'{d.dim_param}': N}} or explicit feeds")
    return tuple(shape)


def random_feeds(model: onnx.ModelProto, seed: int = 0, dims: dict[str, int] | None = None,
                 scale: float = 1.0, image: bool = False) -> dict[str, np.ndarray]:
    """Seeded inputs for every graph input: floats ~ N(0, scale) (``image``: U[0, 1), the
    range of a normalized image), ints in [0, 4), bools."""
    rng = np.random.default_rng(seed)
    inits = {t.name for t in model.graph.initializer}
    feeds = {}
    for vi in model.graph.input:
        if vi.name in inits:
            continue
        dtype = helper.tensor_dtype_to_np_dtype(vi.type.tensor_type.elem_type)
        shape = _input_shape(vi, dims)
        if np.issubdtype(dtype, np.floating) and image:
            feeds[vi.name] = rng.uniform(0.0, 1.0, shape).astype(dtype)
        elif np.issubdtype(dtype, np.floating):
            feeds[vi.name] = (rng.standard_normal(shape) * scale).astype(dtype)
        elif dtype == np.bool_:
            feeds[vi.name] = rng.integers(0, 2, shape).astype(np.bool_)
        else:
            feeds[vi.name] = rng.integers(0, 4, shape).astype(dtype)
    return feeds


def run_all(model: onnx.ModelProto, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    sess = make_session(model, optimize=False)
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, feeds)))


def assert_equivalent(original: onnx.ModelProto, transformed: onnx.ModelProto,
                      feeds: list[dict[str, np.ndarray]] | dict[str, np.ndarray] | None = None,
                      seeds: tuple[int, ...] = (0, 1), dims: dict[str, int] | None = None,
                      rtol: float = RTOL, atol: float = ATOL, scale: float = 1.0,
                      image: bool = False) -> None:
    """Raise AssertionError unless every output of both models agrees on every feed.

    Without ``feeds``, one seeded random feed per seed (see ``random_feeds``).
    """
    if feeds is None:
        feed_list = [random_feeds(original, s, dims, scale, image) for s in seeds]
    elif isinstance(feeds, dict):
        feed_list = [feeds]
    else:
        feed_list = list(feeds)
    ref_sess = make_session(original, optimize=False)
    new_sess = make_session(transformed, optimize=False)
    ref_names = [o.name for o in ref_sess.get_outputs()]
    new_names = [o.name for o in new_sess.get_outputs()]
    assert ref_names == new_names, f"graph outputs differ: {ref_names} vs {new_names}"
    for k, f in enumerate(feed_list):
        ref = ref_sess.run(ref_names, f)
        new = new_sess.run(new_names, f)
        for name, r, n in zip(ref_names, ref, new):
            r, n = np.asarray(r), np.asarray(n)
            assert r.shape == n.shape, f"feed {k}, output {name!r}: shape {n.shape} != {r.shape}"
            assert r.dtype == n.dtype, f"feed {k}, output {name!r}: dtype {n.dtype} != {r.dtype}"
            if np.issubdtype(r.dtype, np.floating):
                np.testing.assert_allclose(n, r, rtol=rtol, atol=atol,
                                           err_msg=f"feed {k}, output {name!r}")
            else:
                np.testing.assert_array_equal(n, r, err_msg=f"feed {k}, output {name!r}")


def op_types(model: onnx.ModelProto) -> list[str]:
    return [n.op_type for n in model.graph.node]


def copy_model(model: onnx.ModelProto) -> onnx.ModelProto:
    m = onnx.ModelProto()
    m.CopyFrom(model)
    return m


def apply(model: onnx.ModelProto, *passes, debug: bool = True, options: dict | None = None):
    """Run pass instances through a checking PassManager on a copy (shapes inferred first).

    Returns (new model, list of PassRecord).
    """
    from lsc.passes.base import PassContext, PassManager, infer_shapes

    pm = PassManager(list(passes), check=True)
    out = pm.run(infer_shapes(copy_model(model)), PassContext(debug=debug, options=options or {}))
    return out, pm.records
