"""Mitigation scenarios: each a documented transformation of a ``Scenario`` (cumulative, in the
order given; docs/criticality.md, "Mitigations").

- ``static``: static-only allocation. The allocating reference post-processor
  (``lsc.tasks.yoloseg.reference``) is replaced by lsc's preallocated ``YoloSegPostprocessor``:
  its heap peak (dynamic, S dynamic) becomes preallocated buffers held all frame (static,
  S static) plus what it still allocates, each as measured, and the frame takes its time.
- ``tmr``: selective TMR of the ``mitigations.tmr.layers`` DPU layers of highest C (layers
  with instructions). Each runs three times back to back (its cycle-model span ×3: two
  re-runs inserted after it, which lengthens everything live across it and the frame), from
  three copies of its instructions and parameters into three output buffers; a majority
  vote forms the output. Replicated pieces take ``mitigations.tmr.severity`` (one upset in
  one replica is outvoted); the voted output keeps its severity from the vote to its last
  use. The on-chip banks are reused, not copied (their time ×3). The vote's own cost is not
  modelled (an assumption; fault injection measures it).
- ``edac``: SECDED + scrubbing on ``mitigations.edac.regions`` (INSTR, PARAM): their bytes
  grow by ``overhead`` (check bits, exposed too) and take ``mitigations.edac.severity`` (a
  single-bit upset is corrected); a scrubber reads every protected word once per
  ``scrub_period_frames``, costed as DDR transfer cycles of the cycle model's bandwidth and
  added to the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from lsc.analysis.criticality import REGION_BLOCK, layer_rows, postproc_pieces
from lsc.analysis.model import Piece, Scenario, Span
from lsc.analysis.severity import Severity, SeverityTable
from lsc.backends.base import StorageMap
from lsc.errors import LscInputError


@dataclass(frozen=True)
class Context:
    storage: StorageMap
    measurement: dict
    severity: SeverityTable
    total: float                 # the unmitigated exposure (byte·s), the O denominator


def static_only(sc: Scenario, ctx: Context) -> Scenario:
    if sc.postprocessor != "reference":
        return replace(sc, name="static", label="+ Static-only allocation", notes=(
            "no allocating post-processor in this system: nothing to move",), detail={})
    rec = ctx.measurement["postprocess"]
    pieces = tuple(p for p in sc.pieces if p.block != "postproc") + tuple(
        p for p in postproc_pieces(ctx.measurement, "lsc", ctx.severity) if p.nbytes > 0)
    detail = {"dynamic_bytes_removed": rec["reference"]["dynamic_peak_bytes"],
              "static_bytes_added": rec["lsc"]["static_bytes"],
              "dynamic_bytes_left": rec["lsc"]["dynamic_peak_bytes"],
              "postprocess_seconds": [rec["reference"]["seconds"], rec["lsc"]["seconds"]]}
    return replace(sc, name="static", label="+ Static-only allocation", pieces=pieces,
                   timeline=replace(sc.timeline, post=rec["lsc"]["seconds"]),
                   postprocessor="lsc", notes=(), detail=detail)


def _tmr_piece(p: Piece, last: int, s_tmr: Severity) -> list[Piece]:
    if p.span is Span.FRAME:                             # instructions, parameters: 3 copies
        return [p.with_(nbytes=3 * p.nbytes, severity=s_tmr)]
    if p.block == "dpu_kernel.banks":                    # reused by the three runs
        return [p.with_(severity=s_tmr)]
    out = [p.with_(nbytes=3 * p.nbytes, severity=s_tmr, hi=min(p.hi, last))]
    if p.hi > last:                                      # the voted copy, until its last use
        out.append(p.with_(span=Span.DPU_AFTER, lo=last, aliased=True))
    return out


def selective_tmr(sc: Scenario, ctx: Context) -> Scenario:
    params = ctx.severity.tmr
    runnable = {la.name: la for la in ctx.storage.layers if la.n_instr}
    ranked = [r.key.split(":", 1)[1] for r in layer_rows(sc, ctx.total)]
    chosen = [n for n in ranked if n in runnable][:params.layers]
    s_tmr = Severity(params.severity, "mitigation")
    steps = sc.timeline.steps
    extra = dict(sc.timeline.extra)
    layers = []
    for name in chosen:
        la = runnable[name]
        last = la.first_instr + la.n_instr - 1
        span = steps[last][1] - steps[la.first_instr][0]
        extra[last] = extra.get(last, 0) + 2 * span
        layers.append({"layer": name, "cycles": span, "added_cycles": 2 * span})
    lasts = {n: runnable[n].first_instr + runnable[n].n_instr - 1 for n in chosen}
    pieces: list[Piece] = []
    for p in sc.pieces:
        pieces += _tmr_piece(p, lasts[p.layer], s_tmr) if p.layer in lasts else [p]
    for e in layers:                                     # the two extra copies, before reuse
        e["added_bytes"] = 2 * sum(p.nbytes for p in sc.pieces if p.layer == e["layer"]
                                   and p.block != "dpu_kernel.banks")
    return replace(sc, name="tmr", label="+ Selective TMR", pieces=tuple(pieces),
                   timeline=replace(sc.timeline, extra=extra), notes=(),
                   detail={"layers": layers, "severity": params.severity})


def edac_scrubbing(sc: Scenario, ctx: Context) -> Scenario:
    params = ctx.severity.edac
    blocks = {REGION_BLOCK[r] for r in params.regions}
    s_edac = Severity(params.severity, "mitigation")
    protected = sum(p.nbytes for p in sc.pieces if p.block in blocks)
    pieces = tuple(p.with_(nbytes=p.nbytes * (1 + params.overhead), severity=s_edac)
                   if p.block in blocks else p for p in sc.pieces)
    scrub_cycles = protected * (1 + params.overhead) / ctx.storage.ddr_bytes_per_cycle
    scrub = scrub_cycles / params.scrub_period_frames / sc.timeline.clock_hz
    return replace(sc, name="edac", label="+ EDAC & memory scrubbing", pieces=pieces,
                   timeline=replace(sc.timeline, scrub=sc.timeline.scrub + scrub), notes=(),
                   detail={"regions": list(params.regions), "protected_bytes": protected,
                           "check_bytes": protected * params.overhead,
                           "scrub_cycles_per_frame": scrub_cycles / params.scrub_period_frames,
                           "severity": params.severity})


MITIGATIONS = {"static": static_only, "tmr": selective_tmr, "edac": edac_scrubbing}
DEFAULT_ORDER = ("static", "tmr", "edac")


def parse(text: str | None) -> tuple[str, ...]:
    """``--mitigations LIST``: comma-separated names, applied cumulatively in that order."""
    if text is None:
        return DEFAULT_ORDER
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in MITIGATIONS]
    if bad:
        raise LscInputError(f"--mitigations: unknown mitigation {bad[0]!r} "
                            f"(known: {', '.join(MITIGATIONS)})")
    if len(set(names)) != len(names):
        raise LscInputError("--mitigations names a mitigation twice")
    return names


def stages(base: Scenario, names: tuple[str, ...], ctx: Context) -> list[Scenario]:
    out = [base]
    for n in names:
        out.append(MITIGATIONS[n](out[-1], ctx))
    return out
