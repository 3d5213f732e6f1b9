"""Observation sessions over a FLOAT model: ORT sessions whose graph outputs are the
tapped tensors the calibration statistics read.

``observer_session``: one session, ORT_ENABLE_BASIC (constant folding, redundant-node
elimination; a fusion never removes a tensor that is a graph output, so every tap is still
produced), no CPU memory arena (each intermediate is freed after its last reader), idle
worker threads that block instead of spinning. ``ObserverChain``: the same model run as
consecutive sub-models holding about ``SEGMENT_TAP_BYTES`` of taps each, so that only one
segment's taps are alive at a time; bit-identical taps (tests/calib/test_quantize.py).
Not for QDQ models (the basic level includes QDQ rewrites).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import onnxruntime as ort

from lsc.ir.graph import model_like, value_dtypes, value_shapes
from lsc.ir.ort import with_outputs


def _observer_options(threads: int) -> ort.SessionOptions:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.enable_cpu_mem_arena = False
    # idle worker threads block instead of spinning: a chain's sessions run one after the
    # other, and a finished session's spinning workers would take the cores from the next
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return opts


def _session(data: bytes, threads: int) -> ort.InferenceSession:
    sess = ort.InferenceSession(data, sess_options=_observer_options(threads),
                                providers=["CPUExecutionProvider"])
    # ORT's Python wrapper keeps the serialized model for the session's lifetime although
    # the C++ session no longer reads it once built: dropping it saves a model-size copy.
    if getattr(sess, "_model_bytes", None) is not None:
        sess._model_bytes = None
    return sess


def observer_session(model: onnx.ModelProto, names: list[str], threads: int
                     ) -> ort.InferenceSession:
    """A CPU session over the FLOAT ``model`` with ``names`` tapped as graph outputs, for
    observation only: ORT_ENABLE_BASIC and the CPU memory arena off (see the module doc).
    Not for QDQ models (basic level includes QDQ rewrites)."""
    return _session(with_outputs(model, names).SerializeToString(), threads)


SEGMENT_TAP_BYTES = 64 << 20     # tapped bytes per statistics-pass segment (ObserverChain)


@dataclass
class _Segment:
    session: ort.InferenceSession
    inputs: list[str]          # read from the feed or from earlier segments
    outputs: list[str]         # taps, then tensors later segments read
    taps: list[str]
    carry: list[str]           # outputs later segments read
    drop: list[str]            # carried tensors this segment is the last reader of
    shared: set[str]           # taps the caller must not overwrite (carried, or feed arrays)


class ObserverChain:
    """The float ``model`` with ``names`` tapped, run as consecutive sub-models (segments)
    so that only one segment's taps are alive at a time, not every tap of the image.

    Nodes no tap depends on are dropped; the others, in graph (topological) order, are cut
    after the node where the tapped bytes since the last cut reach ``budget``. A segment
    reads the tensors it needs from the feed or from earlier segments and outputs its taps
    plus what later segments read. Each node runs once, on the same inputs, with the same
    kernels and session options as in the one-session ``observer_session``, so the taps are
    bit-identical to it (tests/calib/test_quantize.py). It is that one session when the taps
    fit the budget, or when segmenting is not possible here: subgraph attributes, sparse
    initializers, tensors of unknown size or boundary tensors without a type."""

    def __init__(self, model: onnx.ModelProto, names: list[str], threads: int,
                 budget: int | None = None):
        names = list(dict.fromkeys(names))
        g = model.graph
        feed_names = [v.name for v in g.input if v.name not in {t.name for t in g.initializer}]
        parts = _cut(model, [t for t in names if t not in set(feed_names)],
                     SEGMENT_TAP_BYTES if budget is None else budget)
        self.from_feed = [t for t in names if t in set(feed_names)]
        segs = _segments(model, parts, set(names), threads) if parts and len(parts) > 1 else None
        if segs is None:
            self.from_feed = []
            sess = observer_session(model, names, threads)
            segs = [_Segment(sess, feed_names, names, names, [], [], set(names) & set(feed_names))]
        self.segments = segs

    def stream(self, feed: dict[str, np.ndarray]):
        """Yield ``(taps, shared)`` per segment, in order: ``taps`` maps each tap to a fresh
        array (pop them to free them), ``shared`` names those still held elsewhere."""
        if self.from_feed:
            yield {t: feed[t] for t in self.from_feed}, set(self.from_feed)
        carried = dict(feed)
        for seg in self.segments:
            res = seg.session.run(seg.outputs, {k: carried[k] for k in seg.inputs})
            outs = dict(zip(seg.outputs, res))
            del res
            for k in seg.drop:
                carried.pop(k, None)
            carried.update((k, outs[k]) for k in seg.carry)
            taps = {t: outs[t] for t in seg.taps}
            del outs
            yield taps, seg.shared
            del taps


def _cut(model: onnx.ModelProto, taps: list[str], budget: int) -> list[list] | None:
    """Node lists of the segments, or None where the graph cannot be segmented."""
    g = model.graph
    if g.sparse_initializer or any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
                                   for n in g.node for a in n.attribute):
        return None
    shapes, dtypes = value_shapes(model), value_dtypes(model)
    size = {}
    for t in taps:
        shp, dt = shapes.get(t), dtypes.get(t)
        if shp is None or None in shp or not dt:
            return None
        item = onnx.helper.tensor_dtype_to_np_dtype(dt).itemsize
        size[t] = int(np.prod(shp, dtype=np.int64)) * item
    need, kept = set(taps), []
    for n in reversed(g.node):                   # drop what no tap depends on
        if any(o in need for o in n.output):
            kept.append(n)
            need.update(i for i in n.input if i)
    kept.reverse()
    if set(taps) - {o for n in kept for o in n.output}:
        return None                              # a tap no node produces (an initializer)
    parts, cur, acc = [], [], 0
    for n in kept:
        cur.append(n)
        acc += sum(size.get(o, 0) for o in n.output)
        if acc >= budget:
            parts.append(cur)
            cur, acc = [], 0
    if cur:
        parts.append(cur)
    return parts


def _segments(model: onnx.ModelProto, parts: list[list], taps: set[str], threads: int
              ) -> list[_Segment] | None:
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    vi = {v.name: v for v in list(g.input) + list(g.value_info) + list(g.output)}
    produced = [[o for n in p for o in n.output if o] for p in parts]
    reads = []
    for p, made in zip(parts, produced):
        mine = set(made)
        reads.append(list(dict.fromkeys(i for n in p for i in n.input
                                        if i and i not in mine and i not in inits)))
    if any(not vi.get(i) or not vi[i].type.HasField("tensor_type") for r in reads for i in r):
        return None                                 # ORT needs typed graph inputs
    later: list[set[str]] = [set() for _ in parts]
    for k in range(len(parts) - 2, -1, -1):
        later[k] = later[k + 1] | set(reads[k + 1])
    segs = []
    for k, p in enumerate(parts):
        mine_taps = [t for t in produced[k] if t in taps]
        carry = [t for t in produced[k] if t in later[k]]
        outputs = mine_taps + [t for t in carry if t not in set(mine_taps)]
        m = model_like(model, f"{g.name}_segment{k}")
        m.graph.node.extend(p)
        used = dict.fromkeys(i for n in p for i in n.input if i in inits)
        m.graph.initializer.extend(inits[i] for i in used)
        m.graph.input.extend(vi[i] for i in reads[k])
        m.graph.output.extend(vi.get(o) or onnx.ValueInfoProto(name=o) for o in outputs)
        m.graph.value_info.extend(vi[o] for o in produced[k] if o in vi and o not in outputs)
        data = m.SerializeToString()
        del m
        segs.append(_Segment(_session(data, threads), reads[k], outputs, mine_taps, carry,
                             [i for i in reads[k] if i not in later[k]],
                             set(mine_taps) & set(carry)))
    return segs
