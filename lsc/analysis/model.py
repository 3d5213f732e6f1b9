"""The criticality model's typed payloads: storage pieces in a scenario, the frame timeline,
and how a piece's residency follows from it (docs/criticality.md, "Occurrence").

A ``Piece`` is bytes that hold a value over a span of the frame; its exposure is
``nbytes × seconds`` (byte·s), the measure of the region R_M ∩ R_T of the paper's eq. 1 that
it occupies. The span is one of ``Span``'s kinds; DPU spans are instruction steps, turned
into seconds by the ``Timeline`` (the cycle model's per-step cycles, stretched where a
mitigation re-runs a layer).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Mapping

from lsc.analysis.severity import Severity


class Span(str, Enum):
    FRAME = "frame"              # persistent: the whole frame period
    DPU = "dpu"                  # instruction steps [lo, hi]
    DPU_AFTER = "dpu_after"      # from the end of step lo to the end of step hi
    HOST_IN = "host_in"          # host work before the accelerator
    HOST_OUT = "host_out"        # from the accelerator's end to the end of post-processing
    POST = "post"                # post-processing


@dataclass(frozen=True)
class Piece:
    block: str                   # e.g. "dpu_kernel.param", "opencv"
    allocation: str              # static | dynamic
    name: str
    layer: str | None
    nbytes: float
    span: Span
    severity: Severity
    lo: int = 0
    hi: int = 0
    aliased: bool = False        # the same bytes as another piece over another span (a TMR
                                 # layer's voted output): not counted again in the footprint

    def with_(self, **kw) -> "Piece":
        return replace(self, **kw)


@dataclass(frozen=True)
class Timeline:
    """The frame's durations. DPU steps: (start, end) cycles per instruction from the backend's
    cycle model; ``extra`` adds cycles after a step (a re-run of the layer that ends there)."""

    clock_hz: float
    steps: tuple[tuple[int, int], ...]
    host_pre: float
    host_post: float
    post: float
    scrub: float = 0.0
    extra: Mapping[int, int] = field(default_factory=dict)

    def _shift(self, step: int, inclusive: bool) -> int:
        return sum(c for s, c in self.extra.items() if s < step or (inclusive and s == step))

    def start(self, step: int) -> float:
        return (self.steps[step][0] + self._shift(step, False)) / self.clock_hz

    def end(self, step: int) -> float:
        return (self.steps[step][1] + self._shift(step, True)) / self.clock_hz

    @property
    def dpu(self) -> float:
        if not self.steps:
            return 0.0
        return (max(e for _, e in self.steps) + sum(self.extra.values())) / self.clock_hz

    @property
    def frame(self) -> float:
        return self.dpu + self.host_pre + self.host_post + self.post + self.scrub

    def seconds(self, p: Piece) -> float:
        if p.span is Span.FRAME:
            return self.frame
        if p.span is Span.DPU:
            return self.end(p.hi) - self.start(p.lo)
        if p.span is Span.DPU_AFTER:
            return self.end(p.hi) - self.end(p.lo)
        if p.span is Span.HOST_IN:
            return self.host_pre
        if p.span is Span.HOST_OUT:
            return self.host_post + self.post
        return self.post


@dataclass(frozen=True)
class Scenario:
    """One row of the mitigation table: its pieces and timeline, and what it changed."""

    name: str
    label: str
    pieces: tuple[Piece, ...]
    timeline: Timeline
    postprocessor: str | None        # "reference" | "lsc" | None (no YOLO-seg outputs)
    notes: tuple[str, ...] = ()
    detail: Mapping[str, object] = field(default_factory=dict)


def exposure(p: Piece, t: Timeline) -> float:
    """byte·s of a piece in a timeline."""
    return p.nbytes * t.seconds(p)
