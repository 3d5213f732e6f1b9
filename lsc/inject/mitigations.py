"""Mitigations a fault-injection campaign measures (docs/mitigations.md): each a mechanism that
runs on the fault target, with its memory and cycle overhead from the memory plan and the
cycle model.

- ``clamp`` (range restriction, Ranger / FT-ClipAct): every layer's int8 output clamped to
  the [min, max] its golden runs on calibration frames produced. The DPU's requantizer
  saturates only at [-128, 127], so this is an lsc ISA option: a MISC pass over the output at
  the layer's end.
- ``tmr`` / ``tmr-crit`` (selective TMR): k layers (the campaign's measured ranking, or the
  ranking of ``lsc criticality``) run three times from the layer-start state into three
  output buffers; a bytewise majority vote forms the output.
- ``secded`` / ``secded-work``: Hsiao (72,64) SECDED (``lsc.inject.ecc``) on INSTR and PARAM
  (``secded-work``: the whole DDR arena, INSTR, PARAM, IO and WORK) with a scrubber: a
  single-bit upset is corrected, an adjacent double-bit upset in one word detected (DUE).
- ``crc``: a CRC-32 of INSTR and PARAM checked at every frame start, with reload on a
  mismatch: an upset present at frame start is detected and recovered; one arriving
  mid-frame affects that frame only.

``screen(plan, upset)`` decides what the storage-level mechanisms (SECDED, CRC) do with one
upset before anything runs; ``run_mitigated`` runs a frame with every mechanism in place.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from enum import Enum
from math import ceil
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from lsc.backends.base import (Detected, FaultLayer, FaultRun, FaultTarget, Flip, StorageMap,
                               TensorLoc)
from lsc.errors import LscInputError
from lsc.inject import ecc

#: Every mitigation name, in the order they are applied and reported.
NAMES = ("clamp", "tmr", "tmr-crit", "secded", "secded-work", "crc")
#: Names that exclude each other (alternatives compared side by side).
EXCLUSIVE = (("tmr", "tmr-crit"), ("secded", "secded-work"))
#: The DDR arena's storages (the memory plan's regions); the rest are on-chip.
ARENA = ("INSTR", "PARAM", "IO", "WORK")
STATIC = ("INSTR", "PARAM")                  # written by the loader only; constant per frame
ECC_STORAGES = {"secded": STATIC, "secded-work": ARENA}
CRC_STORAGES = STATIC
CRC_BYTES = 4                                # one CRC-32 per covered storage
CLAMP_BOUND_BYTES = 2                        # assumption (lsc ISA option): lo, hi int8 per layer
TMR_COPIES = 3
INT8_RANGE = (-128, 127)                     # what the DPU's requantizer saturates to (docs/isa.md)


def parse(text: str | None) -> tuple[str, ...]:
    """``--mitigations LIST``: comma-separated names → a tuple in canonical order."""
    names = tuple(n.strip() for n in (text or "").split(",") if n.strip())
    bad = [n for n in names if n not in NAMES]
    if bad:
        raise LscInputError(f"--mitigations: unknown mitigation {bad[0]!r} (known: {', '.join(NAMES)})")
    if len(set(names)) != len(names):
        raise LscInputError("--mitigations names a mitigation twice")
    for a, b in EXCLUSIVE:
        if a in names and b in names:
            raise LscInputError(f"--mitigations: {a} and {b} are alternatives; name one")
    return tuple(n for n in NAMES if n in names)


# ------------------------------------------------------------------ the plan
@dataclass(frozen=True)
class EngineConstants:
    """Cycle-model constants the overheads use, read from the compile's report.json
    (``estimated_latency.constants``, each with the source the target file gives)."""

    misc_pixel_parallel: int
    icp: int
    instr_overhead_cycles: int
    ddr_burst_bytes: int
    sources: tuple[tuple[str, str], ...]

    @property
    def misc_bytes_per_cycle(self) -> int:
        return self.misc_pixel_parallel * self.icp

    def misc_pass(self, nbytes: int) -> int:
        """Cycles of one MISC-engine instruction over ``nbytes`` (as the cycle model costs
        ELEW / ACT: ceil(n / (MPP · ICP)) + the per-instruction overhead)."""
        return self.instr_overhead_cycles + ceil(nbytes / self.misc_bytes_per_cycle)


@dataclass(frozen=True)
class Clamp:
    layer: str
    loc: TensorLoc
    end: int                     # applied before this step (the layer's end)
    lo: int
    hi: int


@dataclass(frozen=True)
class MitigationPlan:
    names: tuple[str, ...]
    storages: tuple[tuple[str, int], ...]        # the target's storage sizes
    engine: EngineConstants
    clamps: tuple[Clamp, ...] = ()
    tmr: tuple[FaultLayer, ...] = ()
    tmr_source: str = ""                         # "campaign" | "criticality"
    ecc: tuple[str, ...] = ()                    # SECDED-covered storages
    scrub_period_frames: int = 1
    crc: tuple[tuple[str, int], ...] = ()        # covered storage → golden CRC-32
    images: tuple[tuple[str, bytes], ...] = ()   # golden bytes of the static storages
    calibration_frames: int = 0

    def image(self, storage: str) -> bytes | None:
        return dict(self.images).get(storage)


def _engine_constants(out_dir: Path) -> EngineConstants:
    from lsc.compiler import report as report_io

    rep = report_io.load(out_dir)
    section = (rep.get("backends") or {}).get(rep.get("backend") or "", {})
    c = (section.get("estimated_latency") or {}).get("constants")
    need = ("misc_pixel_parallel", "instruction_overhead_cycles", "ddr_burst_bytes",
            "conv_parallelism")
    if not isinstance(c, dict) or any(k not in c for k in need):
        raise LscInputError(f"{out_dir}/report.json has no cycle-model constants "
                            f"(estimated_latency.constants): mitigations need a DPU compile")
    return EngineConstants(int(c["misc_pixel_parallel"]["value"]),
                           int(c["conv_parallelism"]["value"]["icp"]),
                           int(c["instruction_overhead_cycles"]["value"]),
                           int(c["ddr_burst_bytes"]["value"]),
                           tuple((k, str(c[k]["source"])) for k in need))


def criticality_ranking(out_dir: Path) -> tuple[str, ...]:
    """DPU layer names in the order ``lsc criticality`` ranks them (highest C first)."""
    from lsc.analysis import criticality, severity

    sm, rec, _ = criticality.load_inputs(Path(out_dir))
    base = criticality.baseline(sm, rec, severity.load(None))
    rows = criticality.layer_rows(base, criticality.total_exposure(base))
    return tuple(r.key.split(":", 1)[1] for r in rows)


#: The unmitigated campaign database ``tmr`` takes its measured ranking from by default (the
#: default ``lsc inject run --db``).
RANKING_DB = "inject.db"


def measured_ranking(db_path: Path, sha256: str | None = None) -> tuple[str, ...]:
    """Layers by measured critical-SDC exposure in an unmitigated campaign database, highest
    first: each critical fault stands for its stratum's live exposure over the faults done
    in that stratum (bit·s), summed per layer (the campaign's estimate of each layer's share
    of the per-frame critical-SDC rate)."""
    from lsc.inject import db as campaign_db
    from lsc.inject.faults import SHARED
    from lsc.inject.outcome import Outcome

    con = campaign_db.connect(Path(db_path))
    try:
        meta = campaign_db.meta(con)
        live = {row[0]: row[5] for row in campaign_db.rows(con, "strata")}
        faults = con.execute("SELECT stratum, layer, outcome FROM faults").fetchall()
        host = campaign_db.host_layers(con)                             # host buffers are no DPU layers
    finally:
        con.close()
    if (meta.get("config") or {}).get("mitigations"):
        raise LscInputError(f"{db_path} is a mitigated campaign: tmr ranks layers by an unmitigated one")
    if sha256 is not None and meta.get("sha256") != sha256:
        raise LscInputError(f"{db_path} is a campaign of another binary (sha256 "
                            f"{str(meta.get('sha256'))[:12]}…, this one {sha256[:12]}…)")
    done: dict[int, int] = {}
    for st, _, _ in faults:
        done[st] = done.get(st, 0) + 1
    score: dict[str, float] = {}
    for st, layer, outcome in faults:
        if outcome == Outcome.CRITICAL.value and layer != SHARED and layer not in host:
            score[layer] = score.get(layer, 0.0) + live[st] / done[st]
    return tuple(sorted(score, key=lambda n: (-score[n], n)))


#: ``--tmr-ranking`` value naming the ``lsc criticality`` ranking (anything else: a database).
CRITICALITY = "criticality"


def tmr_ranking(source: str | Path | None, out_dir: Path, sha256: str) -> tuple[tuple[str, ...], str]:
    """``--tmr-ranking``: (layer names, "campaign" | "criticality"): ``criticality`` takes
    ``lsc criticality``'s ranking of OUT_DIR; a path, the measured ranking of that unmitigated
    campaign database of the same binary (``sha256``); None, OUT_DIR/inject.db's."""
    if str(source) == CRITICALITY:
        return criticality_ranking(Path(out_dir)), "criticality"
    db_path = Path(out_dir) / RANKING_DB if source is None else Path(source)
    if source is None and not db_path.is_file():
        raise LscInputError(f"tmr needs the campaign's measured layer ranking: run an unmitigated "
                            f"`lsc inject run {out_dir}` first ({db_path}), pass --tmr-ranking DB|criticality, "
                            f"or use tmr-crit")
    return measured_ranking(db_path, sha256), "campaign"


def _campaign_ranking(out_dir: Path) -> tuple[str, ...]:
    import hashlib

    from lsc.backends import registry
    from lsc.compiler import report as report_io

    artifact = Path(out_dir) / registry.get(report_io.load(out_dir)["backend"]).artifact
    return tmr_ranking(None, Path(out_dir), hashlib.sha256(artifact.read_bytes()).hexdigest())[0]


def _runnable(target: FaultTarget) -> list[FaultLayer]:
    return [la for la in target.layers if la.n_steps > 0]


def _tmr_layers(target: FaultTarget, ranking: Sequence[str], k: int) -> tuple[FaultLayer, ...]:
    by_name = {la.name: la for la in _runnable(target)}
    unknown = [n for n in ranking if n not in {la.name for la in target.layers}]
    if unknown:
        raise LscInputError(f"TMR ranking names layer {unknown[0]!r}, which the binary does not have")
    chosen = [by_name[n] for n in dict.fromkeys(ranking) if n in by_name][:k]
    return tuple(sorted(chosen, key=lambda la: la.first_step))


def _output_ranges(target: FaultTarget, feeds: Mapping, layers: list[FaultLayer]) -> list[tuple[int, int]]:
    """(min, max) of every layer's int8 output at its end in a golden run of ``feeds``
    (``layers`` in step order; one stop per layer end, one machine state held at a time)."""
    out, state, at = [], None, None
    for la in layers:
        end = la.first_step + la.n_steps
        if end != at:
            state = target.execute(feeds if state is None else None, start=state, stop_at=end).state
            at = end
        v = target.read(state, la.output)
        out.append((int(v.min()), int(v.max())))
    return out


def _clamps(target: FaultTarget, frames: Sequence[Mapping]) -> tuple[Clamp, ...]:
    layers = sorted((la for la in _runnable(target) if la.first_step + la.n_steps < target.n_steps),
                    key=lambda la: la.first_step)
    ranges = [_output_ranges(target, feeds, layers) for feeds in frames]
    bounds = [(min(r[i][0] for r in ranges), max(r[i][1] for r in ranges)) for i in range(len(layers))]
    # a layer whose calibration range is the whole int8 range needs no clamp: the
    # requantizer's saturation already expresses it
    return tuple(Clamp(la.name, la.output, la.first_step + la.n_steps, lo, hi)
                 for la, (lo, hi) in zip(layers, bounds) if (lo, hi) != INT8_RANGE)


def _static_images(target: FaultTarget, feeds: Mapping) -> tuple[tuple[str, bytes], ...]:
    state = target.execute(feeds, stop_at=0).state
    return tuple((s, target.read(state, storage_loc(target, s)).tobytes())
                 for s in STATIC if s in target.storages)


def plan(names: str | Sequence[str], target: FaultTarget, out_dir: Path, frames: Sequence[Mapping], *,
         tmr_k: int = 3, tmr_ranking: Sequence[str] | None = None, tmr_source: str = "campaign",
         scrub_period_frames: int = 1) -> MitigationPlan:
    """Everything the named mitigations need, measured once: clamp bounds from golden runs
    on ``frames`` (calibration frames, distinct from the campaign's), the TMR layers, the
    golden images and CRCs of INSTR and PARAM, the cycle-model constants. ``tmr`` takes the
    k layers of ``tmr_ranking`` (default: ``measured_ranking`` of the unmitigated campaign
    database OUT_DIR/inject.db; ``tmr_source`` says where a given one came from, "campaign" or
    "criticality"); ``tmr-crit`` the k that ``lsc criticality`` ranks first."""
    names = parse(names if isinstance(names, str) else ",".join(names))
    if not frames:
        raise LscInputError("mitigations need at least one calibration frame")
    if tmr_k < 1 or scrub_period_frames < 1:
        raise LscInputError("--tmr-k and the scrub period must be at least 1")
    engine = _engine_constants(Path(out_dir))
    images = _static_images(target, frames[0])
    kw: dict = {}
    if "clamp" in names:
        kw["clamps"] = _clamps(target, frames)
    if "tmr" in names:
        ranking = _campaign_ranking(Path(out_dir)) if tmr_ranking is None else tmr_ranking
        kw["tmr"] = _tmr_layers(target, ranking, tmr_k)
        kw["tmr_source"] = "campaign" if tmr_ranking is None else tmr_source
    if "tmr-crit" in names:
        kw["tmr"] = _tmr_layers(target, criticality_ranking(Path(out_dir)), tmr_k)
        kw["tmr_source"] = "criticality"
    for n in ("secded", "secded-work"):
        if n in names:
            kw["ecc"] = tuple(s for s in ECC_STORAGES[n] if s in target.storages)
    if "crc" in names:
        kw["crc"] = tuple((s, zlib.crc32(img)) for s, img in images if s in CRC_STORAGES)
    return MitigationPlan(names, tuple(sorted(target.storages.items())), engine, images=images,
                          scrub_period_frames=scrub_period_frames,
                          calibration_frames=len(frames), **kw)


# ------------------------------------------------------------------ screening
class Decision(Enum):
    RUN = "run"                   # the upset reaches the machine
    CORRECTED = "corrected"       # removed before it can matter (ECC, CRC reload)
    DETECTED = "detected"         # detected, not corrected: a DUE


def _upset(flip: Flip | Sequence[Flip]) -> tuple[Flip, ...]:
    flips = (flip,) if isinstance(flip, Flip) else tuple(flip)
    if not flips or len({(f.storage, f.step) for f in flips}) != 1:
        raise LscInputError("an upset is one or more bit flips in one storage at one step")
    return flips


def _ecc_decision(plan: MitigationPlan, flips: tuple[Flip, ...]) -> Decision:
    if flips[0].storage not in plan.ecc:
        return Decision.RUN
    image = plan.image(flips[0].storage)
    worst = Decision.CORRECTED
    words: dict[int, set[int]] = {}
    for f in flips:
        words.setdefault(f.byte // ecc.WORD_BYTES, set()).add(f.byte % ecc.WORD_BYTES * 8 + f.bit)
    for w, bits in sorted(words.items()):
        # the golden word where the storage has a fixed image; the syndrome of this linear
        # code depends only on the error pattern, so a zero word gives the same decision
        word = np.zeros(ecc.WORD_BYTES, np.uint8)
        if image is not None:
            raw = np.frombuffer(image[w * ecc.WORD_BYTES:(w + 1) * ecc.WORD_BYTES], np.uint8)
            word[:raw.size] = raw
        if ecc.flip_status(word, tuple(sorted(bits))) is ecc.WordStatus.DETECTED:
            worst = Decision.DETECTED
    return worst


def _pre_frame(plan: MitigationPlan, flips: tuple[Flip, ...]) -> bool:
    """An upset in a CRC-covered storage present when the frame starts (step 0: arrived
    before the frame's first instruction, including every earlier frame's tail)."""
    return flips[0].step == 0 and flips[0].storage in dict(plan.crc)


def screen(plan: MitigationPlan, flip: Flip | Sequence[Flip]) -> Decision:
    """What SECDED and the frame-start CRC do with one upset (one flip, or adjacent flips in
    one storage at one step): DETECTED (an uncorrectable ECC word), CORRECTED (an ECC
    single-bit error; a CRC-covered upset present at frame start, reloaded), or RUN."""
    flips = _upset(flip)
    d = _ecc_decision(plan, flips)
    if d is not Decision.RUN:
        return d
    return Decision.CORRECTED if _pre_frame(plan, flips) else Decision.RUN


def _upsets(faults: Iterable[Flip]) -> list[tuple[Flip, ...]]:
    """Faults grouped into upsets: flips sharing storage, step and 64-bit word."""
    groups: dict[tuple, list[Flip]] = {}
    for f in faults:
        groups.setdefault((f.storage, f.step, f.byte // ecc.WORD_BYTES), []).append(f)
    return [tuple(g) for g in groups.values()]


# ------------------------------------------------------------------ running
def frame_check(target: FaultTarget, plan: MitigationPlan, state) -> tuple[str, ...]:
    """The CRC-covered storages whose CRC-32 in ``state`` differs from the golden one."""
    return tuple(s for s, crc in plan.crc
                 if zlib.crc32(target.read(state, storage_loc(target, s)).tobytes()) != crc)


def reload(target: FaultTarget, plan: MitigationPlan, state, storages: Sequence[str]):
    """``state`` with ``storages`` rewritten from the golden images (the loader's reload)."""
    for s in storages:
        state = target.write(state, storage_loc(target, s), np.frombuffer(plan.image(s), np.int8))
    return state


def storage_loc(target: FaultTarget, storage: str) -> TensorLoc:
    """The whole of one storage as a location."""
    return TensorLoc(storage, storage, 0, target.storages[storage])


def apply_flip(target: FaultTarget, state, f: Flip):
    """``state`` with one bit flipped (an upset already present in it)."""
    loc = TensorLoc(f.storage, f.storage, f.byte, 1)
    b = target.read(state, loc).view(np.uint8) ^ np.uint8(1 << f.bit)
    return target.write(state, loc, b.view(np.int8))


def _in_loc(f: Flip, loc: TensorLoc) -> bool:
    """Whether the flipped byte is one of ``loc``'s bytes (a strided view: ``row`` bytes every
    ``stride``)."""
    rel = f.byte - loc.offset
    if f.storage != loc.storage or rel < 0:
        return False
    if not loc.stride:
        return rel < loc.nbytes
    pixel, col = divmod(rel, loc.stride)
    return pixel < loc.nbytes // loc.row and col < loc.row


def copy_of(f: Flip) -> int:
    """The TMR copy an upset in a triplicated layer falls in: the three copies take equal
    time, so an upset is in each with probability 1/3; the copy is drawn from a hash of the
    upset (deterministic, independent of its step and of worker count), and the upset keeps
    its step relative to the layer, so the same fault list is comparable with and without."""
    return zlib.crc32(f"{f.storage}:{f.byte}:{f.bit}:{f.step}".encode()) % TMR_COPIES


def _copy_faults(layer: FaultLayer, faults: Sequence[Flip]) -> list[list[Flip]]:
    """The layer's faults over its three copies (``copy_of``). Each copy has its own banks
    (it LOADs what it reads), instruction register and output buffer; an arena upset outside
    the layer's output (its inputs, parameters, instructions, other live buffers) is in the
    one physical byte every copy reads, so it stays for the later copies (not outvoted)."""
    copies: list[list[Flip]] = [[] for _ in range(TMR_COPIES)]
    for f in faults:
        k = copy_of(f)
        copies[k].append(f)
        if f.storage in ARENA and not _in_loc(f, layer.output):
            for j in range(k + 1, TMR_COPIES):
                copies[j].append(replace(f, step=layer.first_step))
    return [sorted(c, key=lambda f: f.step) for c in copies]


def vote(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray | None:
    """Bytewise majority of three copies; None where some byte has no two copies equal."""
    out = np.where((a == b) | (a == c), a, b)
    if np.any((a != b) & (a != c) & (b != c)):
        return None
    return out


def _tmr(target: FaultTarget, state, layer: FaultLayer, faults: Sequence[Flip]):
    end = layer.first_step + layer.n_steps
    steps, outs, last = 0, [], None
    for copy in _copy_faults(layer, faults):
        r = target.execute(start=state, faults=copy, stop_at=end)
        steps += r.steps
        outs.append(target.read(r.state, layer.output))
        last = r.state
    voted = vote(*outs)
    if voted is None:
        raise Detected(end, f"TMR vote of layer {layer.name}: no two copies agree")
    return target.write(last, layer.output, voted), steps


def _clamp(target: FaultTarget, state, c: Clamp):
    x = target.read(state, c.loc)
    y = np.clip(x, c.lo, c.hi).astype(np.int8)
    return state if np.array_equal(x, y) else target.write(state, c.loc, y)


def _actions(plan: MitigationPlan, start: int) -> list[tuple[int, int, object]]:
    """(step, order, action) in execution order from step ``start``: the clamps at a layer's
    end (before the state at that step), then a TMR layer starting there."""
    inside = [la.name for la in plan.tmr if la.first_step < start < la.first_step + la.n_steps]
    if inside:
        raise LscInputError(f"cannot resume inside triplicated layer {inside[0]!r}")
    acts = [(c.end, 0, c) for c in plan.clamps if c.end > start]
    acts += [(la.first_step, 1, la) for la in plan.tmr if la.first_step >= start]
    return sorted(acts, key=lambda a: (a[0], a[1]))


def _screened(plan: MitigationPlan, faults: Iterable[Flip]) -> tuple[list[Flip], list[Flip]]:
    """(faults that reach the machine mid-frame, CRC-covered upsets present at frame start);
    SECDED's decisions applied (a detected word raises Detected)."""
    run, pre = [], []
    for up in _upsets(faults):
        d = _ecc_decision(plan, up)
        if d is Decision.DETECTED:
            raise Detected(up[0].step, f"SECDED: uncorrectable word {up[0].byte // 8} in "
                                       f"{up[0].storage}")
        if d is Decision.CORRECTED:
            continue
        (pre if _pre_frame(plan, up) else run).extend(up)
    return sorted(run, key=lambda f: f.step), pre


class _Frame:
    """One mitigated frame in progress: the machine state at step ``cur`` (None: not started),
    the instructions run so far, the snapshots taken."""

    def __init__(self, target: FaultTarget, feeds: Mapping, faults: list[Flip],
                 snapshot_at: Sequence[int], converge: Mapping[int, object] | None):
        self.target, self.feeds, self.faults = target, feeds, faults
        self.want, self.converge = set(snapshot_at), dict(converge or {})
        self.state, self.cur, self.steps = None, 0, 0
        self.snapshots: dict[int, object] = {}
        self.result: FaultRun | None = None          # set once the frame has ended

    def mark(self) -> None:
        if self.state is not None and self.cur in self.want:
            self.snapshots.setdefault(self.cur, self.state)

    def advance(self, to: int | None) -> bool:
        """Run to step ``to`` (None: the end); False once the frame has ended (converged)."""
        self.mark()
        if to is not None and self.state is not None and to <= self.cur:
            return True
        lo, hi = self.cur, self.target.n_steps if to is None else to
        snaps = [s for s in self.want if lo < s < hi or (s == lo and self.state is None)]
        conv = {s: g for s, g in self.converge.items() if lo < s < hi}
        r = self.target.execute(self.feeds if self.state is None else None, start=self.state,
                                faults=[f for f in self.faults if lo <= f.step < hi],
                                snapshot_at=sorted(snaps), stop_at=to, converge=conv or None)
        self.steps += r.steps
        self.snapshots.update(r.snapshots)
        if to is None or r.converged is not None:
            self.result = FaultRun(r.outputs, self.steps, self.snapshots, None, r.converged)
            return False
        self.state, self.cur = r.state, to
        return True


def run_mitigated(target: FaultTarget, plan: MitigationPlan, feeds: Mapping,
                  faults: Iterable[Flip] = (), *, resume: tuple[int, object] | None = None,
                  snapshot_at: Sequence[int] = (),
                  converge: Mapping[int, object] | None = None) -> FaultRun:
    """One frame with every mitigation of ``plan`` in place; raises Detected on a DUE.

    ``snapshot_at``: steps at which to return the mitigated machine state (a step inside a
    triplicated layer has none); ``resume``: (step, state) of such a snapshot of a fault-free
    mitigated run of the same plan and frame, to start there (every fault at or after that
    step); ``converge``: step → fault-free mitigated state, to stop early when the machine
    equals it (``FaultRun.converged``, as ``FaultTarget.execute``)."""
    faults, pre = _screened(plan, faults)
    fr = _Frame(target, feeds, faults, snapshot_at, converge)
    if resume is not None:
        fr.cur, fr.state = resume
    if pre:                                      # the frame-start CRC check, for real
        if fr.cur != 0:
            raise LscInputError("an upset present at frame start needs a run from step 0")
        if fr.state is None:
            fr.state = target.execute(feeds, stop_at=0).state
        for f in pre:
            fr.state = apply_flip(target, fr.state, f)
        fr.state = reload(target, plan, fr.state, frame_check(target, plan, fr.state))
    for at, _, act in _actions(plan, fr.cur):
        if not fr.advance(at):
            return fr.result
        if isinstance(act, Clamp):
            fr.state = _clamp(target, fr.state, act)
            continue
        fr.mark()
        end = act.first_step + act.n_steps
        fr.state, n = _tmr(target, fr.state, act, [f for f in faults if at <= f.step < end])
        fr.cur, fr.steps = end, fr.steps + n
    fr.advance(None)
    return fr.result


# ------------------------------------------------------------------ overheads
@dataclass(frozen=True)
class Cost:
    name: str
    memory_bytes: int
    cycles: int
    basis: str                   # how it was computed (docs/mitigations.md)


@dataclass(frozen=True)
class Overhead:
    memory_bytes: int
    memory_frac: float           # of the DDR arena (INSTR + PARAM + IO + WORK)
    cycles: int                  # per frame
    cycle_frac: float            # of the cycle model's frame
    breakdown: tuple[Cost, ...]


def _ddr_cycles(nbytes: int, engine: EngineConstants, sm: StorageMap) -> int:
    """Cycles to move ``nbytes`` contiguous bytes over DDR (whole bursts, as LOAD/SAVE)."""
    burst = engine.ddr_burst_bytes
    return ceil(ceil(nbytes / burst) * burst / sm.ddr_bytes_per_cycle)


def _layer_span(sm: StorageMap, name: str) -> int:
    la = next(x for x in sm.layers if x.name == name)
    first, last = la.first_instr, la.first_instr + la.n_instr - 1
    return sm.step_cycles[last][1] - sm.step_cycles[first][0]


def _cost_clamp(plan: MitigationPlan, sm: StorageMap) -> Cost:
    cyc = sum(plan.engine.misc_pass(c.loc.nbytes) for c in plan.clamps)
    return Cost("clamp", CLAMP_BOUND_BYTES * len(plan.clamps), cyc,
                f"one MISC pass per clamped layer ({len(plan.clamps)}): overhead + "
                f"ceil(bytes / (MPP x ICP = {plan.engine.misc_bytes_per_cycle})); "
                f"{CLAMP_BOUND_BYTES} bound bytes per layer")


def _cost_tmr(plan: MitigationPlan, sm: StorageMap) -> Cost:
    mem = cyc = 0
    for la in plan.tmr:
        n = la.output.nbytes
        mem += (TMR_COPIES - 1) * n
        vote_cycles = plan.engine.misc_pass(TMR_COPIES * n) + _ddr_cycles((TMR_COPIES + 1) * n, plan.engine, sm)
        cyc += (TMR_COPIES - 1) * _layer_span(sm, la.name) + vote_cycles
    name = "tmr" if "tmr" in plan.names else "tmr-crit"
    return Cost(name, mem, cyc, f"{len(plan.tmr)} layers: 2 extra runs of each layer's cycle-model "
                f"span + a vote (MISC pass over 3 copies + DDR moves of 3 copies in, 1 out); "
                f"2 extra output buffers")


def _cost_ecc(plan: MitigationPlan, sm: StorageMap) -> Cost:
    sizes = dict(plan.storages)
    covered = sum(sizes[s] for s in plan.ecc)
    check = sum(ecc.n_words(sizes[s]) for s in plan.ecc)
    scrub = ceil(_ddr_cycles(covered + check, plan.engine, sm) / plan.scrub_period_frames)
    name = "secded-work" if "secded-work" in plan.names else "secded"
    return Cost(name, check, scrub, f"1 check byte per 64-bit word of {'+'.join(plan.ecc)}; "
                f"scrub reads data + check once per {plan.scrub_period_frames} frame(s); "
                f"inline decode assumed free (a 72-bit interface)")


def _cost_crc(plan: MitigationPlan, sm: StorageMap) -> Cost:
    sizes = dict(plan.storages)
    covered = sum(sizes[s] for s, _ in plan.crc)
    return Cost("crc", CRC_BYTES * len(plan.crc), _ddr_cycles(covered, plan.engine, sm),
                f"read {'+'.join(s for s, _ in plan.crc)} once per frame at DDR bandwidth "
                f"(CRC assumed computed at read speed); reload on detection not counted")


def _arena_bytes(plan: MitigationPlan) -> int:
    sizes = dict(plan.storages)
    return sum(sizes.get(s, 0) for s in ARENA)


def overhead(plan: MitigationPlan, storage_map: StorageMap) -> Overhead:
    """Memory (bytes beside the DDR arena) and cycles per frame each mitigation adds."""
    parts = []
    if plan.clamps:
        parts.append(_cost_clamp(plan, storage_map))
    if plan.tmr:
        parts.append(_cost_tmr(plan, storage_map))
    if plan.ecc:
        parts.append(_cost_ecc(plan, storage_map))
    if plan.crc:
        parts.append(_cost_crc(plan, storage_map))
    base_mem = _arena_bytes(plan)
    base_cyc = storage_map.total_cycles
    mem, cyc = sum(p.memory_bytes for p in parts), sum(p.cycles for p in parts)
    return Overhead(mem, mem / base_mem if base_mem else 0.0, cyc,
                    cyc / base_cyc if base_cyc else 0.0, tuple(parts))


# ------------------------------------------------------------------ the overhead table
def _main(argv: list[str] | None = None) -> int:
    """``python -m lsc.inject.mitigations OUT_DIR LIST``: the overheads as JSON."""
    import argparse
    import json
    from dataclasses import asdict

    from lsc.backends import registry
    from lsc.compiler import report as report_io
    from lsc.inject.campaign import calibration_frames

    ap = argparse.ArgumentParser(prog="python -m lsc.inject.mitigations")
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("mitigations")
    ap.add_argument("--tmr-k", type=int, default=3)
    ap.add_argument("--tmr-ranking", default=None, help="comma-separated layer names")
    ap.add_argument("--scrub-period", type=int, default=1)
    a = ap.parse_args(argv)
    rep = report_io.load(a.out_dir)
    backend = registry.get(rep["backend"])
    path = a.out_dir / backend.artifact
    target = backend.fault_target(path)
    ranking = a.tmr_ranking.split(",") if a.tmr_ranking else None
    p = plan(parse(a.mitigations), target, a.out_dir, calibration_frames(target),
             tmr_k=a.tmr_k, tmr_ranking=ranking, scrub_period_frames=a.scrub_period)
    sm = backend.storage_map(path, rep["backends"][backend.name])
    ov = overhead(p, sm)
    print(json.dumps({"mitigations": list(p.names), "tmr_layers": [la.name for la in p.tmr],
                      "clamped_layers": len(p.clamps), "arena_bytes": _arena_bytes(p),
                      "frame_cycles": sm.total_cycles, **asdict(ov)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
