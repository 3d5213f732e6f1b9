"""Host storage classes: upsets in the host memory of a frame (docs/faults.md, "Host storages").

The host side of a frame, in order (``HostPlan.stages``): the target's "before" stage (the
graph inputs quantized into the DPU's IO entries), the accelerator, the target's "after"
stages (exits dequantized, the CPU subgraphs of the decode tail), then the post-processing
stages of ``lsc.tasks.yoloseg.YoloSegPostprocessor`` (``POST_STAGES``) when the outputs are a
YOLOv8-seg head. The storages (``HostStorage``):

- HOST_IN: the graph inputs as the host hands them in (float32), read by the quantize;
- HOST_OUT: the host values made after the accelerator (dequantized exits, the CPU
  subgraphs' outputs, the graph outputs), read by the later stages and the post-processing;
- POST: every buffer the post-processor allocated (sizes: the arrays' dtype × shape); live
  only those ``POST_LIVE`` names between the stage after their write and their last read,
  the rest is scratch written and read inside one stage (dead: masked by exposure).

A buffer is live from the stage after the one that writes it through the last stage that
reads it (a stage-level superset, as the DPU's live ranges are instruction-level ones); a
persistent buffer (constants, state carried across frames) is live the whole frame and its
upset acts at the stage that reads it. Times: ``stage_seconds`` (the footprint record's
measured host phases, split by a measured stage record).

Injection (``HostRunner``): HOST_IN flips the float input, quantizes it again (an unchanged
quantized input is masked without simulation) and runs the DPU program from its first step
(early stop against the golden snapshots); the others flip the live array at the stage's
start and run the rest of the host pipeline on the cached golden DPU state (no DPU
simulation). Flips before the post-processing are judged as DPU upsets are (raw outputs,
then detections); flips inside it on the detections (identical → masked). A host pipeline
that raises is a DUE.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from statistics import median

import numpy as np

from lsc.backends.base import Detected, FaultTarget, LiveRange
from lsc.errors import LscInputError, LscInternalError
from lsc.inject.outcome import Judge, Outcome, Thresholds
from lsc.ir.bits import same_bit_maps, same_bits
from lsc.tasks.yoloseg.postprocess import YoloSegPostprocessor


class HostStorage(str, Enum):
    """The host storage classes (what sampling, the report and ``--measured`` read)."""

    HOST_IN = "HOST_IN"
    HOST_OUT = "HOST_OUT"
    POST = "POST"

    @property
    def block(self) -> str:
        """The ``lsc criticality`` block whose memory holds it."""
        return "postproc" if self is HostStorage.POST else "dpu_runtime"


HOST_STORAGES = tuple(s.value for s in HostStorage)
POST_STAGES = YoloSegPostprocessor.STAGES
#: POST buffers live across stages: name → (first live stage, last live stage, persistent).
#: Persistent: a constant (the anchor ids) or state kept across frames (the mask planes and
#: their last-written rectangles); its upset acts at the named stage, its read.
POST_LIVE: dict[str, tuple[str, str, bool]] = {
    "_conf": ("decode", "decode", False), "_order": ("decode", "gather", False),
    "_cand": ("nms", "gather", False), "_cand_cls": ("nms", "gather", False),
    "_nms.keep": ("gather", "gather", False), "_boxes": ("masks", "masks", False),
    "_scores": ("masks", "masks", False), "_classes": ("masks", "masks", False),
    "_coef": ("masks", "masks", False), "_anchor_ids": ("rank", "rank", True),
    "_masks.masks": ("masks", "masks", True), "_masks._dirty": ("masks", "masks", True)}
#: Post stages reading each graph output of a YOLOv8-seg head (output0, output1).
POST_READS = (("rank", "decode", "gather"), ("masks",))
STAGE_RECORD = "inject-host-stages.json"
STAGE_RECORD_VERSION = 1
FRAMES = 3                                   # timed frames after one warm-up frame


# ---------------------------------------------------------------------- the post-processor, staged
def post_buffers(post) -> dict[str, np.ndarray]:
    """Every array the post-processor (and its NMS and mask assembler) allocated, by name,
    views of another array left out."""
    out: dict[str, np.ndarray] = {}
    for prefix, obj in (("", post), ("_nms.", post._nms), ("_masks.", post._masks)):
        for k, v in vars(obj).items():
            arrays = [(f"{k}", v)] if isinstance(v, np.ndarray) else \
                [(f"{k}[{i}]", a) for i, a in enumerate(v) if isinstance(a, np.ndarray)] if isinstance(v, list) \
                else []
            out.update({prefix + n: a for n, a in arrays if a.base is None and a.ndim})
    return dict(sorted(out.items()))


# ---------------------------------------------------------------------- the layout
@dataclass(frozen=True)
class HostBuffer:
    """One host array inside its storage: bytes [offset, offset + nbytes); live over host
    stages [first, last] (first > last: never live)."""

    storage: str
    name: str
    offset: int
    nbytes: int
    first: int
    last: int
    persistent: bool


@dataclass(frozen=True)
class HostPlan:
    """The host side of one binary: stage names and phases in frame order, the buffers."""

    stages: tuple[str, ...]
    phases: tuple[str, ...]
    buffers: tuple[HostBuffer, ...]

    @property
    def sizes(self) -> dict[str, int]:
        out = {s: 0 for s in HOST_STORAGES}
        for b in self.buffers:
            out[b.storage] += b.nbytes
        return {s: n for s, n in out.items() if n}

    def buffer_at(self, storage: str, byte: int) -> HostBuffer:
        for b in self.buffers:
            if b.storage == storage and b.offset <= byte < b.offset + b.nbytes:
                return b
        raise LscInputError(f"{storage} has no byte {byte}")

    def ranges(self) -> list[LiveRange]:
        return [LiveRange(b.storage, b.offset, b.nbytes, b.first, b.last, b.name, b.persistent)
                for b in self.buffers if b.first <= b.last and b.nbytes]


def _value_ranges(target: FaultTarget, values: dict, n_target: int, post_present: bool) -> list[tuple]:
    """(storage, name, nbytes, first, last) of the target's host values."""
    outs = list(target.output_names)
    end = n_target - 1 + (len(POST_STAGES) if post_present else 0)
    rows = []
    for v in target.host_values:
        reads = list(v.reads)
        if v.output and post_present and outs.index(v.name) < 2:
            reads += [n_target + POST_STAGES.index(s) for s in POST_READS[outs.index(v.name)]]
        elif v.output:
            reads.append(end)                # the caller reads it after the last stage (no time)
        last = max(reads, default=-1)
        storage = HostStorage.HOST_IN.value if v.written < 0 else HostStorage.HOST_OUT.value
        rows.append((storage, v.name, int(np.asarray(values[v.name]).nbytes), v.written + 1, last))
    return rows


def plan(target: FaultTarget, values: dict, post) -> HostPlan:
    """The host plan of ``target`` from one frame's host values (name → array) and the
    post-processor (None: no YOLOv8-seg head)."""
    n = len(target.host_stages)
    stages = tuple(s.name for s in target.host_stages) + (POST_STAGES if post is not None else ())
    phases = tuple(s.phase for s in target.host_stages) + (("post",) * len(POST_STAGES) if post is not None else ())
    rows = [(s, name, nb, f, la, False) for s, name, nb, f, la in _value_ranges(target, values, n, post is not None)]
    if post is not None:
        for name, arr in post_buffers(post).items():
            first, last, pers = POST_LIVE.get(name, (None, None, False))
            f, la = (n + POST_STAGES.index(first), n + POST_STAGES.index(last)) if first else (1, 0)
            rows.append((HostStorage.POST.value, "post." + name, int(arr.nbytes), f, la, pers))
    buffers, offset = [], {s: 0 for s in HOST_STORAGES}
    for s, name, nb, f, la, pers in sorted(rows, key=lambda r: (HOST_STORAGES.index(r[0]), r[1])):
        buffers.append(HostBuffer(s, name, offset[s], nb, f, la, pers))
        offset[s] += nb
    return HostPlan(stages, phases, tuple(buffers))


# ---------------------------------------------------------------------- golden host run
class _Golden:
    """One frame's fault-free host side: the DPU states at its first step and its last END,
    the host values after each stage, the post-processor's state before the post stages."""

    def __init__(self, target: FaultTarget, feeds: dict, post=None, post_state: dict | None = None):
        first, end = target.accelerator_span()
        run = target.execute(feeds, snapshot_at=sorted({first, end}))
        self.feeds, self.start, self.end = feeds, run.snapshots[first], run.snapshots[end]
        self.values: dict[str, np.ndarray] = {n: np.asarray(v) for n, v in feeds.items()}
        self.outputs = target.host_tail(self.end, lambda j, env: self.values.update(env))
        self.values.update(self.outputs)
        self.post_state, self.detections = None, None
        if post is not None:
            self.attach_post(post, post_state)

    def attach_post(self, post, post_state: dict | None) -> None:
        """Run the post-processor (from ``post_state``) on this frame's outputs: its state
        before the post stages and the golden detections."""
        _restore(post, post_state)
        o0, o1 = self.outputs.values()
        post(o0, o1)
        self.post_state = _snapshot(post)
        self.detections = post(o0, o1).copy()


def _snapshot(post) -> dict[str, np.ndarray]:
    return {n: a.copy() for n, a in post_buffers(post).items()}


def _restore(post, state: dict | None) -> None:
    if state is not None:
        for n, a in post_buffers(post).items():
            np.copyto(a, state[n])


def _flip(arr: np.ndarray, byte: int, bits: range) -> None:
    if not arr.flags.c_contiguous:               # reshape would copy: the flip would be lost
        raise LscInternalError(f"host buffer of shape {arr.shape} is not C-contiguous")
    flat = arr.reshape(-1).view(np.uint8)
    for b in bits:
        flat[byte] ^= np.uint8(1 << b)


def _post_of(outputs: dict, target: FaultTarget, th: Thresholds):
    hw = tuple(int(d) for d in target.inputs[0].shape[2:4]) if target.inputs else (0, 0)
    return Judge(outputs, hw, th).post


def first_frame_plan(target: FaultTarget, feeds: dict, th: Thresholds | None = None):
    """(plan, golden run of ``feeds``, post-processor or None, its state before any frame):
    the plan's sizes are those of the arrays the golden run allocates."""
    g = _Golden(target, feeds)
    post = _post_of(g.outputs, target, th or Thresholds())
    zero = _snapshot(post) if post is not None else None
    if post is not None:
        g.attach_post(post, zero)
    return plan(target, g.values, post), g, post, zero


# ---------------------------------------------------------------------- times
def _stage_times(target: FaultTarget, host: HostPlan, g: _Golden, post, frames: int = FRAMES) -> dict:
    """Median seconds of each "after" and post stage over ``frames`` frames (one warm-up)."""
    n = len(target.host_stages)
    marks: list[tuple[int, float]] = []
    mark = lambda j, *_: marks.append((j, time.perf_counter()))  # noqa: E731
    per: dict[str, list[float]] = {}
    for _ in range(frames + 1):
        marks.clear()
        outs = target.host_tail(g.end, lambda j, env: mark(j) if j < n else None)
        if post is not None:
            _restore(post, g.post_state)
            o0, o1 = outs.values()
            post(o0, o1, at=lambda j: mark(n + j))
        mark(len(host.stages))
        for (j, a), (_, b) in zip(marks, marks[1:]):
            if j < len(host.stages) and host.phases[j] != "before":
                per.setdefault(host.stages[j], []).append(b - a)
    return {k: round(median(v[1:] or v), 6) for k, v in per.items()}


def stage_seconds(out_dir: Path, target: FaultTarget, host: HostPlan, g: _Golden, post) -> np.ndarray:
    """Seconds of each host stage: the footprint record's measured phases (before the
    accelerator; after it; the post-processor's time), each split over its stages in
    proportion to the stage times of OUT_DIR/inject-host-stages.json (measured and recorded
    the first time, like the footprint record)."""
    from lsc.analysis import footprint

    art = Path(target.path).name
    rec = footprint.load_or_measure(Path(out_dir), art)
    sha = footprint.artifact_sha(Path(out_dir), art)
    path = Path(out_dir) / STAGE_RECORD
    stages = footprint.read_record(path, STAGE_RECORD_VERSION, sha)
    if stages is None:
        stages = footprint.write_record(path, {"version": STAGE_RECORD_VERSION, "artifact": art,
                                               "artifact_sha256": sha,
                                               "seconds": _stage_times(target, host, g, post)})
    post_total = ((rec.get("postprocess") or {}).get("lsc") or {}).get("seconds")
    totals = {"before": rec["host_seconds"]["before_accelerator"],
              "after": rec["host_seconds"]["after_accelerator"], "post": post_total}
    out = np.zeros(len(host.stages))
    for phase, total in totals.items():
        idx = [j for j, p in enumerate(host.phases) if p == phase]
        if not idx:
            continue
        if total is None:
            raise LscInputError(f"{path.parent / footprint.RECORD_NAME} has no post-processing time "
                                f"(rerun lsc criticality --remeasure)")
        w = np.array([stages["seconds"].get(host.stages[j], 0.0) for j in idx]) if len(idx) > 1 else np.ones(1)
        w = w / w.sum() if w.sum() > 0 else np.full(len(idx), 1.0 / len(idx))
        out[idx] = total * w
    return out


@dataclass(frozen=True)
class HostModel:
    """What sampling needs: the plan, each stage's seconds, and the frame the host storages
    are exposed over (host stages + the accelerator's frame, run one after the other)."""

    plan: HostPlan
    seconds: np.ndarray
    frame_seconds: float

    def range_seconds(self, r: LiveRange) -> float:
        return self.frame_seconds if r.persistent else float(self.seconds[r.first_step:r.last_step + 1].sum())

    def draw_stage(self, r: LiveRange, u: float) -> int:
        """The stage a flip at time fraction ``u`` of the range lands before (∝ stage time);
        a persistent buffer's flip acts at its read."""
        if r.persistent:
            return r.first_step
        cum = np.concatenate([[0.0], np.cumsum(self.seconds[r.first_step:r.last_step + 1])])
        if cum[-1] <= 0:
            return r.first_step
        j = int(np.searchsorted(cum, u * cum[-1], side="right")) - 1
        return r.first_step + min(max(j, 0), r.last_step - r.first_step)


def host_model(target: FaultTarget, dpu_frame_seconds: float) -> HostModel | None:
    """The host model of a target loaded from OUT_DIR (None: no host side)."""
    if target.path is None or target.accelerator_span() is None:
        return None
    from lsc.data.feeds import load_inputs

    feeds = load_inputs(None, target.inputs, n=1)[0]
    host, g, post, _ = first_frame_plan(target, feeds)
    secs = stage_seconds(Path(target.path).parent, target, host, g, post)
    return HostModel(host, secs, float(secs.sum()) + dpu_frame_seconds)


# ---------------------------------------------------------------------- injection
class HostRunner:
    """Runs host faults for an Engine (its target, frames, golden DPU runs and judge)."""

    def __init__(self, engine):
        self.e = engine
        self._plan: HostPlan | None = None
        self._post = None
        self._zero = None
        self._golden: dict[int, _Golden] = {}

    def golden(self, frame: int) -> _Golden:
        if frame not in self._golden:
            t = self.e.target
            if self._plan is None:
                self._plan, g, self._post, self._zero = first_frame_plan(t, self.e.frames[frame], self.e.th)
                self._golden[frame] = g
            else:
                self._golden[frame] = _Golden(t, self.e.frames[frame], self._post, self._zero)
        return self._golden[frame]

    def run(self, fault) -> tuple[Outcome, str, int, int | None]:
        """(outcome, reason, instructions simulated, converged step) of one host fault."""
        if self.e.target.accelerator_span() is None:
            raise LscInputError(f"storage {fault.storage} needs a target with a host side")
        self.e.golden(fault.frame)              # the judge, and the DPU snapshots HOST_IN resumes at
        g = self.golden(fault.frame)
        buf = self._plan.buffer_at(fault.storage, fault.byte)
        bits = range(fault.bit, fault.bit + fault.width)
        try:
            with np.errstate(all="ignore"):      # a flipped float may overflow or be NaN: judged, not warned
                return self._dispatch(g, fault, buf, bits)
        except Detected as exc:
            return Outcome.DUE, f"detected: {exc.reason}"[:200], 0, None
        except LscInternalError:
            raise
        except Exception as exc:                 # noqa: BLE001 - the host pipeline failed
            return Outcome.DUE, f"host pipeline raised {type(exc).__name__}: {exc}"[:200], 0, None

    def _dispatch(self, g: _Golden, fault, buf: HostBuffer, bits: range):
        if fault.storage == HostStorage.HOST_IN.value:
            return self._host_in(g, fault.frame, buf, fault.byte - buf.offset, bits)
        return self._after(g, buf, fault.byte - buf.offset, bits, fault.step)

    def _host_in(self, g: _Golden, frame: int, buf: HostBuffer, byte: int, bits: range):
        feeds = {n: np.array(v, copy=True) for n, v in g.feeds.items()}
        _flip(feeds[buf.name], byte, bits)
        st = self.e.target.enter(feeds, g.start)
        if st is None:
            return Outcome.MASKED, "quantized input unchanged", 0, None
        checks = {s: v for s, v in self.e.golden(frame).snapshots.items() if s > g.start.step}
        run = self.e.target.execute(start=st, converge=checks or None)
        if run.converged is not None:
            return Outcome.MASKED, "state re-joined the golden run", run.steps, run.converged
        return (*self._judge_outputs(g, run.outputs), run.steps, None)

    def _after(self, g: _Golden, buf: HostBuffer, byte: int, bits: range, stage: int):
        n = len(self.e.target.host_stages)
        if stage < n:                            # before a target stage: run the host tail
            def edit(j, env):                   # not made yet this frame: its writer overwrites the flip
                if j == stage and buf.name in env:
                    env[buf.name] = np.array(env[buf.name], copy=True, order="C")
                    _flip(env[buf.name], byte, bits)
            outputs = self.e.target.host_tail(g.end, edit)
            return (*self._judge_outputs(g, outputs), 0, None)
        return (*self._judge_post(g, buf, byte, bits, stage - n), 0, None)

    def _judge_outputs(self, g: _Golden, outputs: dict) -> tuple[Outcome, str]:
        """As DPU upsets are judged: identical raw outputs → masked, else the detections."""

        if same_bit_maps(outputs, g.outputs):
            return Outcome.MASKED, "outputs identical"
        if self._post is None:
            return Outcome.CRITICAL, "outputs differ (no detection head to judge)"
        _restore(self._post, g.post_state)
        o0, o1 = outputs.values()
        dets = self._post(o0, o1).copy()
        return self.e.judge.compare(g.detections, dets)

    def _judge_post(self, g: _Golden, buf: HostBuffer, byte: int, bits: range, j: int) -> tuple[Outcome, str]:
        """A flip at post stage ``j``: the detections (identical → masked)."""
        outputs = dict(g.outputs)
        arrays = post_buffers(self._post)
        _restore(self._post, g.post_state)
        if buf.storage == HostStorage.HOST_OUT.value:
            outputs[buf.name] = target = np.array(outputs[buf.name], copy=True, order="C")
        else:
            target = arrays[buf.name[len("post."):]]
        o0, o1 = outputs.values()                # every post run starts with a restore: the flip goes with it
        dets = self._post(o0, o1, at=lambda k: _flip(target, byte, bits) if k == j else None).copy()
        if _same_detections(dets, g.detections):
            return Outcome.MASKED, "detections identical"
        return self.e.judge.compare(g.detections, dets)


def _same_detections(a, b) -> bool:
    return all(same_bits(x, y) for x, y in ((a.boxes, b.boxes), (a.scores, b.scores),
                                            (a.classes, b.classes), (a.masks, b.masks)))
