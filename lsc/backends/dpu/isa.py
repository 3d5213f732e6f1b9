"""The lsc DPU ISA: opcodes, the one encode table, encode/decode, operand checks, listing.

Every instruction is 32 bytes: eight little-endian uint32 words. Word 0 bits 0–7 hold the
opcode and bits 8–23 the layer id (which lowered layer the instruction belongs to; the
cycle model and ``lsc diff --per-layer`` group by it). ``FIELDS`` below is the single
source of truth for every field's (word, lowest bit, width, signedness); docs/isa.md is
generated from the same table's meaning and must agree with it (a test checks the table
against the document). Bits no field covers are reserved and must be zero: ``decode``
rejects an instruction that sets one, so a random bit flip rarely decodes silently.

Operand checks (``check``) guarantee that executing the instruction touches only the
on-chip banks and the arena regions it may touch; the loader runs them on every
instruction and the simulator re-runs them when a hook may have modified the arena.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from lsc.backends.dpu.act import ACT_NAMES, Act
from lsc.errors import LscInputError

INSTR_BYTES = 32
WORDS = INSTR_BYTES // 4

OPCODES: dict[str, int] = {
    "END": 0x00, "LOAD": 0x01, "SAVE": 0x02,
    "CONV": 0x10, "DWCONV": 0x11, "DECONV": 0x12,
    "POOL": 0x20, "ELEW": 0x30, "UPSAMPLE": 0x40, "ACT": 0x50,
}
OPNAMES = {v: k for k, v in OPCODES.items()}

BANKS = ("FMAP", "WGT", "BIAS")                 # LOAD/SAVE ``bank`` field values 0, 1, 2
ACTS = ACT_NAMES                                # the ``act`` field's names by code (lsc.backends.dpu.act)
POOL_MODES = ("max", "avg")
ELEW_KINDS = ("add", "mul")
ROUNDING = ("dpu", "even")                      # rnd field: 0 half toward +inf, 1 half to even

#: The engines (queues) of the machine, by the bit they have in ``dep_wait`` / ``dep_signal``.
ENGINES = ("LOAD", "SAVE", "CONV", "MISC")
#: Which engine runs each opcode (END is the barrier at the end of a subgraph, on no engine).
ENGINE_OF: dict[str, str | None] = {
    "END": None, "LOAD": "LOAD", "SAVE": "SAVE", "CONV": "CONV", "DECONV": "CONV",
    "DWCONV": "MISC", "POOL": "MISC", "ELEW": "MISC", "UPSAMPLE": "MISC", "ACT": "MISC",
}

#: Hardware limits the operand checks enforce beyond the field widths (docs/isa.md, "Limits").
#: ELEW add input shifts and output shift: the ranges AMD Quark's fix-position refinement keeps
#: eltwise add shifts in (read 0..7, write -7..25; /work/shared/reference/dpu-target.md);
#: lsc applies the same output range to ELEW mul (an assumption: no public figure for mul).
ELEW_SHIFT_IN = (0, 7)
ELEW_SHIFT_OUT = (-7, 25)

#: Dependency tokens (docs/isa.md "Engines and dependency tokens"): word 5 bits 24..31 of every
#: instruction, free in every opcode's layout. ``dep_wait`` bit e: take one token from engine e
#: before starting; ``dep_signal`` bit e: give one token to engine e on completion.
_DEPS = [("dep_wait", 5, 24, 4, False), ("dep_signal", 5, 28, 4, False)]
_COMMON = [("op", 0, 0, 8, False), ("layer", 0, 8, 16, False)] + _DEPS
_CONV = _COMMON + [
    ("act", 0, 24, 3, False), ("rnd", 0, 27, 1, False),
    ("in_addr", 1, 0, 20, False), ("kh", 1, 20, 6, False), ("kw", 1, 26, 6, False),
    ("out_addr", 2, 0, 20, False), ("stride_h", 2, 20, 4, False), ("stride_w", 2, 24, 4, False),
    ("pad_t", 2, 28, 4, False),
    ("wgt_addr", 3, 0, 20, False), ("pad_b", 3, 20, 4, False), ("pad_l", 3, 24, 4, False),
    ("pad_r", 3, 28, 4, False),
    ("bias_addr", 4, 0, 16, False), ("shift_cut", 4, 16, 6, False), ("shift_bias", 4, 22, 6, True),
    ("in_h", 5, 0, 12, False), ("in_w", 5, 12, 12, False),
    ("in_c", 6, 0, 13, False), ("out_c", 6, 13, 13, False),
    ("out_h", 7, 0, 12, False), ("out_w", 7, 12, 12, False), ("act_pos", 7, 24, 6, True),
]
_MOVE = _COMMON + [
    ("bank", 0, 24, 2, False), ("ddr_addr", 1, 0, 32, False), ("bank_addr", 2, 0, 20, False),
    ("count", 3, 0, 20, False), ("length", 4, 0, 20, False), ("ddr_stride", 5, 0, 24, False),
    ("bank_stride", 6, 0, 20, False),
]

#: The one encode table: opcode name -> [(field, word, lsb, width, signed)].
FIELDS: dict[str, list[tuple[str, int, int, int, bool]]] = {
    "END": list(_COMMON),
    "LOAD": _MOVE,
    "SAVE": _MOVE,
    "CONV": _CONV,
    "DWCONV": _CONV,
    "DECONV": _CONV,
    "POOL": _COMMON + [
        ("mode", 0, 24, 2, False), ("rnd", 0, 27, 1, False),
        ("in_addr", 1, 0, 20, False), ("stride_h", 1, 20, 6, False), ("stride_w", 1, 26, 6, False),
        ("out_addr", 2, 0, 20, False), ("pad_t", 2, 20, 4, False), ("pad_b", 2, 24, 4, False),
        ("pad_l", 2, 28, 4, False),
        ("kh", 3, 0, 9, False), ("kw", 3, 9, 9, False), ("pad_r", 3, 18, 4, False),
        ("shift", 3, 22, 6, False),
        ("mult", 4, 0, 16, False),
        ("in_h", 5, 0, 12, False), ("in_w", 5, 12, 12, False),
        ("c", 6, 0, 13, False),
        ("out_h", 7, 0, 12, False), ("out_w", 7, 12, 12, False),
    ],
    "ELEW": _COMMON + [
        ("kind", 0, 24, 2, False), ("act", 0, 26, 3, False), ("rnd", 0, 29, 1, False),
        ("bcast", 0, 30, 1, False),
        ("a_addr", 1, 0, 20, False), ("b_addr", 2, 0, 20, False), ("out_addr", 3, 0, 20, False),
        ("n", 4, 0, 20, False),
        ("shift_a", 5, 0, 5, False), ("shift_b", 5, 5, 5, False), ("shift_out", 5, 10, 7, True),
        ("c", 6, 0, 13, False),
    ],
    "UPSAMPLE": _COMMON + [
        ("in_addr", 1, 0, 20, False), ("out_addr", 2, 0, 20, False),
        ("fh", 3, 0, 6, False), ("fw", 3, 6, 6, False),
        ("in_h", 5, 0, 12, False), ("in_w", 5, 12, 12, False), ("c", 6, 0, 13, False),
    ],
    "ACT": _COMMON + [
        ("act", 0, 24, 3, False), ("rnd", 0, 27, 1, False),
        ("in_addr", 1, 0, 20, False), ("out_addr", 2, 0, 20, False), ("n", 3, 0, 20, False),
        ("shift_in", 4, 0, 5, False), ("shift_cut", 4, 8, 6, False), ("act_pos", 4, 16, 6, True),
    ],
}


def _masks() -> dict[str, list[int]]:
    out = {}
    for name, fields in FIELDS.items():
        used = [0] * WORDS
        for _, w, lsb, width, _ in fields:
            m = ((1 << width) - 1) << lsb
            if used[w] & m:
                raise AssertionError(f"{name}: overlapping fields in word {w}")
            used[w] |= m
        out[name] = used
    return out


USED_BITS = _masks()


@dataclass
class Instr:
    """One decoded instruction: ``op`` name and its field values (``op`` field excluded)."""

    op: str
    f: dict[str, int] = field(default_factory=dict)

    def __getitem__(self, key: str) -> int:
        return self.f[key]


def field_max(op: str, name: str) -> int:
    """The largest value field ``name`` of ``op`` encodes (the limits the target data states
    for lsc's ISA, e.g. UPSAMPLE fh 63, come from these widths)."""
    width, signed = next((w, sg) for n, _, _, w, sg in FIELDS[op] if n == name)
    return (1 << (width - 1)) - 1 if signed else (1 << width) - 1


def make(op: str, **fields: int) -> Instr:
    """An instruction with every field of ``op`` present (missing ones are 0)."""
    spec = FIELDS[op]
    vals = {name: 0 for name, *_ in spec if name != "op"}
    for k, v in fields.items():
        if k not in vals:
            raise ValueError(f"{op} has no field {k!r}")
        vals[k] = int(v)
    return Instr(op, vals)


def encode(ins: Instr) -> bytes:
    """32 bytes; raises ValueError when a value does not fit its field."""
    words = [0] * WORDS
    for name, w, lsb, width, signed in FIELDS[ins.op]:
        v = OPCODES[ins.op] if name == "op" else ins.f.get(name, 0)
        lo, hi = ((-(1 << (width - 1)), (1 << (width - 1)) - 1) if signed else (0, (1 << width) - 1))
        if not lo <= v <= hi:
            raise ValueError(f"{ins.op}.{name}={v} does not fit {width} bits")
        words[w] |= (v & ((1 << width) - 1)) << lsb
    return struct.pack("<8I", *words)


def decode(raw: bytes, index: int = 0) -> Instr:
    """Decode 32 bytes; LscInputError on an unknown opcode or a set reserved bit."""
    if len(raw) != INSTR_BYTES:
        raise LscInputError(f"instruction {index}: {len(raw)} bytes, expected {INSTR_BYTES}")
    words = struct.unpack("<8I", raw)
    code = words[0] & 0xFF
    op = OPNAMES.get(code)
    if op is None:
        raise LscInputError(f"instruction {index}: unknown opcode 0x{code:02x}")
    for w, used in enumerate(USED_BITS[op]):
        if words[w] & ~used & 0xFFFFFFFF:
            raise LscInputError(f"instruction {index} ({op}): reserved bits set in word {w}")
    vals = {}
    for name, w, lsb, width, signed in FIELDS[op]:
        if name == "op":
            continue
        v = (words[w] >> lsb) & ((1 << width) - 1)
        if signed and v >= 1 << (width - 1):
            v -= 1 << width
        vals[name] = v
    return Instr(op, vals)


def encode_stream(instrs: list[Instr]) -> bytes:
    return b"".join(encode(i) for i in instrs)


def decode_stream(raw: bytes) -> list[Instr]:
    if len(raw) % INSTR_BYTES:
        raise LscInputError(f"instruction stream of {len(raw)} bytes is not a multiple of {INSTR_BYTES}")
    return [decode(raw[i:i + INSTR_BYTES], i // INSTR_BYTES) for i in range(0, len(raw), INSTR_BYTES)]


# ----------------------------------------------------------------------------- operand checks

def conv_out(size: int, k: int, s: int, p0: int, p1: int) -> int:
    return (size + p0 + p1 - k) // s + 1


def _bad(index: int, op: str, msg: str) -> LscInputError:
    return LscInputError(f"instruction {index} ({op}): {msg}")


def _act_rules(index: int, op: str, act: int, cut: int, pos: int) -> None:
    """Operand rules of the activation table (``cut`` = the effective rounding shift)."""
    exact = (Act.HARDSWISH_EXACT, Act.HARDSIGMOID_EXACT)
    if (act == Act.RELU6 or act in exact or Act(act).is_hard) and cut + pos < 0:
        raise _bad(index, op, "act_pos + shift_cut must be >= 0")
    if act in exact and cut + pos > 28:
        raise _bad(index, op, "exact hard-swish/sigmoid need act_pos + shift_cut <= 28")
    if Act(act).is_hard and pos + min(4, cut) < 0:
        raise _bad(index, op, "hard-swish/sigmoid need act_pos + guard bits >= 0")


@dataclass(frozen=True)
class Span:
    """Bytes one instruction reads or writes: ``count`` rows of ``length`` bytes, ``stride``
    apart, from ``addr`` in ``space`` (a bank of ``BANKS`` or "DDR", the arena)."""

    space: str
    write: bool
    addr: int
    count: int
    length: int
    stride: int
    what: str

    @property
    def end(self) -> int:
        return self.addr + (self.count - 1) * self.stride + self.length


def _flat(space: str, write: bool, addr: int, n: int, what: str) -> Span:
    return Span(space, write, addr, 1, n, n, what)


def _conv_spans(op: str, f: dict) -> tuple[Span, ...]:
    oc, kh, kw = f["out_c"], f["kh"], f["kw"]
    wbytes = oc * kh * kw * (1 if op == "DWCONV" else f["in_c"])
    return (_flat("FMAP", False, f["in_addr"], f["in_h"] * f["in_w"] * f["in_c"], "input tile"),
            _flat("WGT", False, f["wgt_addr"], wbytes, "depthwise weights" if op == "DWCONV" else "weights"),
            _flat("BIAS", False, f["bias_addr"], 4 * oc, "bias"),
            _flat("FMAP", True, f["out_addr"], f["out_h"] * f["out_w"] * oc, "output tile"))


def _move_spans(op: str, f: dict) -> tuple[Span, ...]:
    load = op == "LOAD"
    bank = BANKS[f["bank"]] if f["bank"] < len(BANKS) else f"bank{f['bank']}"
    return (Span("DDR", not load, f["ddr_addr"], f["count"], f["length"], f["ddr_stride"], "arena range"),
            Span(bank, load, f["bank_addr"], f["count"], f["length"], f["bank_stride"], "bank range"))


#: Operand spans per opcode (one fact: the bank checks, the hazard check and the cycle model's
#: traffic all read them).
_SPANS = {
    "END": lambda op, f: (),
    "LOAD": _move_spans, "SAVE": _move_spans,
    "CONV": _conv_spans, "DWCONV": _conv_spans, "DECONV": _conv_spans,
    "POOL": lambda op, f: (_flat("FMAP", False, f["in_addr"], f["in_h"] * f["in_w"] * f["c"], "input tile"),
                           _flat("FMAP", True, f["out_addr"], f["out_h"] * f["out_w"] * f["c"], "output tile")),
    "ELEW": lambda op, f: (_flat("FMAP", False, f["a_addr"], f["n"], "input a"),
                           _flat("FMAP", False, f["b_addr"], f["c"] if f["bcast"] else f["n"], "input b"),
                           _flat("FMAP", True, f["out_addr"], f["n"], "output")),
    "ACT": lambda op, f: (_flat("FMAP", False, f["in_addr"], f["n"], "input"),
                          _flat("FMAP", True, f["out_addr"], f["n"], "output")),
    "UPSAMPLE": lambda op, f: (
        _flat("FMAP", False, f["in_addr"], f["in_h"] * f["in_w"] * f["c"], "input tile"),
        _flat("FMAP", True, f["out_addr"], f["in_h"] * f["fh"] * f["in_w"] * f["fw"] * f["c"], "output tile")),
}


def operands(ins: Instr) -> tuple[Span, ...]:
    """Every byte range ``ins`` reads or writes (after ``check`` accepted it)."""
    return _SPANS[ins.op](ins.op, ins.f)


def _conv_rules(index: int, op: str, f: dict) -> None:
    kh, kw, sh, sw = f["kh"], f["kw"], f["stride_h"], f["stride_w"]
    ih, iw, ic, oc = f["in_h"], f["in_w"], f["in_c"], f["out_c"]
    if min(kh, kw, sh, sw, ih, iw, ic, oc) < 1:
        raise _bad(index, op, "zero kernel, stride or tile dimension")
    if f["act"] >= len(ACTS):
        raise _bad(index, op, f"unknown activation {f['act']}")
    if op == "DECONV":
        if (kh, kw) != (sh, sw) or any(f[p] for p in ("pad_t", "pad_b", "pad_l", "pad_r")):
            raise _bad(index, op, "DECONV needs kernel == stride and no padding")
        oh, ow = ih * sh, iw * sw
    else:
        if f["pad_t"] >= kh or f["pad_b"] >= kh or f["pad_l"] >= kw or f["pad_r"] >= kw:
            raise _bad(index, op, "padding not below the kernel size")
        oh = conv_out(ih, kh, sh, f["pad_t"], f["pad_b"])
        ow = conv_out(iw, kw, sw, f["pad_l"], f["pad_r"])
    if (oh, ow) != (f["out_h"], f["out_w"]) or oh < 1 or ow < 1:
        raise _bad(index, op, f"output tile {f['out_h']}x{f['out_w']} does not follow from the input "
                              f"(expected {oh}x{ow})")
    if op == "DWCONV" and ic != oc:
        raise _bad(index, op, "depthwise needs in_c == out_c")
    sb, cut = f["shift_bias"], f["shift_cut"]
    if sb < 0 and cut - sb > 16:
        raise _bad(index, op, f"shift_bias {sb} needs shift_cut - shift_bias <= 16")
    _act_rules(index, op, f["act"], cut - min(sb, 0), f["act_pos"])


def _move_rules(index: int, op: str, f: dict) -> None:
    if f["bank"] >= len(BANKS):
        raise _bad(index, op, f"bank {f['bank']} does not exist")
    if f["count"] == 0 or f["length"] == 0:
        raise _bad(index, op, "empty transfer")
    if f["count"] > 1 and (f["ddr_stride"] < f["length"] or f["bank_stride"] < f["length"]):
        raise _bad(index, op, "stride smaller than row length")


def _pool_rules(index: int, op: str, f: dict) -> None:
    kh, kw, sh, sw = f["kh"], f["kw"], f["stride_h"], f["stride_w"]
    if min(kh, kw, sh, sw, f["in_h"], f["in_w"], f["c"]) < 1 or f["mode"] >= len(POOL_MODES):
        raise _bad(index, op, "zero kernel/stride/dimension or unknown mode")
    if f["pad_t"] >= kh or f["pad_b"] >= kh or f["pad_l"] >= kw or f["pad_r"] >= kw:
        raise _bad(index, op, "padding not below the kernel size")
    oh = conv_out(f["in_h"], kh, sh, f["pad_t"], f["pad_b"])
    ow = conv_out(f["in_w"], kw, sw, f["pad_l"], f["pad_r"])
    if (oh, ow) != (f["out_h"], f["out_w"]) or oh < 1 or ow < 1:
        raise _bad(index, op, f"output tile {f['out_h']}x{f['out_w']} does not follow from the input")


def _elew_rules(index: int, op: str, f: dict) -> None:
    n, c = f["n"], f["c"]
    if n < 1 or f["kind"] >= len(ELEW_KINDS) or f["act"] > Act.RELU:
        raise _bad(index, op, "empty tile, unknown kind or activation other than none/relu")
    if f["bcast"] and (c < 1 or n % c):
        raise _bad(index, op, "broadcast needs n to be a multiple of c")
    lo, hi = ELEW_SHIFT_IN
    if not (lo <= f["shift_a"] <= hi and lo <= f["shift_b"] <= hi):
        raise _bad(index, op, f"input shifts {f['shift_a']}, {f['shift_b']} outside the eltwise range [{lo}, {hi}]")
    lo, hi = ELEW_SHIFT_OUT
    if not lo <= f["shift_out"] <= hi:
        raise _bad(index, op, f"output shift {f['shift_out']} outside the eltwise range [{lo}, {hi}]")


def _act_instr_rules(index: int, op: str, f: dict) -> None:
    if f["n"] < 1:
        raise _bad(index, op, "empty tile")
    if f["act"] >= len(ACTS):
        raise _bad(index, op, f"unknown activation {f['act']}")
    _act_rules(index, op, f["act"], f["shift_cut"], f["act_pos"])


def _upsample_rules(index: int, op: str, f: dict) -> None:
    if min(f["in_h"], f["in_w"], f["c"], f["fh"], f["fw"]) < 1:
        raise _bad(index, op, "zero dimension or factor")


#: Field rules per opcode (before the operand spans are checked against banks and regions).
_RULES = {"END": lambda i, op, f: None, "LOAD": _move_rules, "SAVE": _move_rules,
          "CONV": _conv_rules, "DWCONV": _conv_rules, "DECONV": _conv_rules, "POOL": _pool_rules,
          "ELEW": _elew_rules, "ACT": _act_instr_rules, "UPSAMPLE": _upsample_rules}


def check(ins: Instr, index: int, banks: tuple[int, int, int],
          readable: list[tuple[int, int]], writable: list[tuple[int, int]],
          dw_wgt: int | None = None) -> None:
    """Raise LscInputError unless every operand of ``ins`` stays inside its bank/region.

    ``banks`` = (FMAP, WGT, BIAS) sizes in bytes; ``dw_wgt`` the depthwise weight bank (DWCONV
    weights must lie in its first bytes of WGT; default: the whole WGT bank);
    ``readable``/``writable`` are arena [start, end) ranges LOAD may read and SAVE may write.
    """
    op, f = ins.op, ins.f
    _RULES[op](index, op, f)
    limits = dict(zip(BANKS, banks))
    for sp in operands(ins):
        if sp.space == "DDR":
            ranges = writable if sp.write else readable
            if not any(a <= sp.addr and sp.end <= b for a, b in ranges):
                raise _bad(index, op, f"arena range [{sp.addr}, {sp.end}) outside the regions it may "
                                      f"{'write' if sp.write else 'read'}")
            continue
        dw = sp.what == "depthwise weights" and dw_wgt is not None
        limit = dw_wgt if dw else limits[sp.space]
        what = "depthwise weight bank" if dw else "bank"
        if sp.addr < 0 or sp.length <= 0 or sp.end > limit:
            raise _bad(index, op, f"{sp.what} [{sp.addr}, {sp.end}) outside its {what} of {limit} bytes")


# ----------------------------------------------------------------------------- listing

def deps_text(f: dict) -> str:
    """The dependency tokens of an instruction as text ('' when it has none)."""
    parts = [f"{word} {','.join(e for k, e in enumerate(ENGINES) if f.get(key, 0) >> k & 1)}"
             for word, key in (("wait", "dep_wait"), ("signal", "dep_signal")) if f.get(key, 0)]
    return f"  [{'; '.join(parts)}]" if parts else ""


def asm(ins: Instr) -> str:
    """One line of assembly for ``ins`` (its dependency tokens in brackets at the end)."""
    return _asm(ins) + deps_text(ins.f)


def _asm(ins: Instr) -> str:
    f, op = ins.f, ins.op
    head = f"{op:<8} L{f.get('layer', 0):<4}"
    if op == "END":
        return head.rstrip()
    if op in ("LOAD", "SAVE"):
        arrow = "<-" if op == "LOAD" else "->"
        return (f"{head} {BANKS[f['bank']] if f['bank'] < 3 else f['bank']}@0x{f['bank_addr']:05x} {arrow} "
                f"ddr@0x{f['ddr_addr']:08x}  {f['count']}x{f['length']}B "
                f"stride ddr={f['ddr_stride']} bank={f['bank_stride']}")
    if op in ("CONV", "DWCONV", "DECONV"):
        return (f"{head} in@0x{f['in_addr']:05x}[{f['in_h']}x{f['in_w']}x{f['in_c']}] "
                f"k={f['kh']}x{f['kw']} s={f['stride_h']}x{f['stride_w']} "
                f"p={f['pad_t']},{f['pad_b']},{f['pad_l']},{f['pad_r']} w@0x{f['wgt_addr']:05x} "
                f"b@0x{f['bias_addr']:04x} -> out@0x{f['out_addr']:05x}[{f['out_h']}x{f['out_w']}x{f['out_c']}] "
                f"cut={f['shift_cut']} sb={f['shift_bias']} act={_name(ACTS, f['act'])}"
                f"({f['act_pos']}) rnd={_name(ROUNDING, f['rnd'])}")
    if op == "POOL":
        return (f"{head} {_name(POOL_MODES, f['mode'])} in@0x{f['in_addr']:05x}[{f['in_h']}x{f['in_w']}x{f['c']}] "
                f"k={f['kh']}x{f['kw']} s={f['stride_h']}x{f['stride_w']} "
                f"p={f['pad_t']},{f['pad_b']},{f['pad_l']},{f['pad_r']} -> out@0x{f['out_addr']:05x}"
                f"[{f['out_h']}x{f['out_w']}x{f['c']}] mult={f['mult']} shift={f['shift']} "
                f"rnd={_name(ROUNDING, f['rnd'])}")
    if op == "ELEW":
        return (f"{head} {_name(ELEW_KINDS, f['kind'])} a@0x{f['a_addr']:05x}<<{f['shift_a']} "
                f"b@0x{f['b_addr']:05x}<<{f['shift_b']}{' bcast c=' + str(f['c']) if f['bcast'] else ''} "
                f"-> out@0x{f['out_addr']:05x} n={f['n']} >>{f['shift_out']} act={_name(ACTS, f['act'])} "
                f"rnd={_name(ROUNDING, f['rnd'])}")
    if op == "ACT":
        return (f"{head} {_name(ACTS, f['act'])} in@0x{f['in_addr']:05x}<<{f['shift_in']} -> "
                f"out@0x{f['out_addr']:05x} n={f['n']} cut={f['shift_cut']} pos={f['act_pos']} "
                f"rnd={_name(ROUNDING, f['rnd'])}")
    return (f"{head} in@0x{f['in_addr']:05x}[{f['in_h']}x{f['in_w']}x{f['c']}] x{f['fh']}x{f['fw']} "
            f"-> out@0x{f['out_addr']:05x}")


def _name(names, i):
    return names[i] if 0 <= i < len(names) else f"?{i}"
