"""ISA encodings: golden bytes per instruction, round trips, strict decoding, docs table."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from lsc.backends.dpu import isa
from lsc.errors import LscInputError

GOLDEN = Path(__file__).parent / "golden" / "isa_encodings.json"
DOC = Path(__file__).parents[3] / "docs" / "isa.md"


def _sample(op: str) -> isa.Instr:
    """Every field of ``op`` set to a distinct in-range value (max for the widest ones)."""
    vals = {}
    for k, (name, w, lsb, width, signed) in enumerate(isa.FIELDS[op]):
        if name == "op":
            continue
        hi = (1 << (width - 1)) - 1 if signed else (1 << width) - 1
        v = (k * 2654435761 + width) % (hi + 1)
        vals[name] = -v if signed and k % 2 else v
    return isa.make(op, **vals)


def _current() -> dict:
    return {op: isa.encode(_sample(op)).hex() for op in isa.OPCODES}


def test_golden_bytes_for_every_instruction():
    if os.environ.get("LSC_REGEN_GOLDEN"):
        GOLDEN.write_text(json.dumps(_current(), indent=1, sort_keys=True) + "\n")
    golden = json.loads(GOLDEN.read_text())
    assert set(golden) == set(isa.OPCODES)
    assert _current() == golden


def test_hand_checked_conv_encoding():
    ins = isa.make("CONV", layer=3, act=1, rnd=0, in_addr=0, kh=3, kw=3, out_addr=0x100, stride_h=1, stride_w=1,
                   pad_t=1, wgt_addr=0, pad_b=1, pad_l=1, pad_r=1, bias_addr=0, shift_cut=7, shift_bias=-1,
                   in_h=10, in_w=20, in_c=16, out_c=32, out_h=10, out_w=20, act_pos=4)
    words = [0x10 | 3 << 8 | 1 << 24, 3 << 20 | 3 << 26, 0x100 | 1 << 20 | 1 << 24 | 1 << 28,
             1 << 20 | 1 << 24 | 1 << 28, 7 << 16 | 0x3F << 22, 10 | 20 << 12, 16 | 32 << 13, 10 | 20 << 12 | 4 << 24]
    assert isa.encode(ins) == b"".join(w.to_bytes(4, "little") for w in words)


@pytest.mark.parametrize("op", sorted(isa.OPCODES))
def test_round_trip(op):
    ins = _sample(op)
    raw = isa.encode(ins)
    assert len(raw) == isa.INSTR_BYTES
    back = isa.decode(raw)
    assert back.op == op and back.f == ins.f


def test_field_overflow_and_unknown_field():
    with pytest.raises(ValueError, match="does not fit"):
        isa.encode(isa.make("CONV", kh=64))
    with pytest.raises(ValueError, match="no field"):
        isa.make("END", kh=1)


def test_decode_rejects_unknown_opcode_and_reserved_bits():
    with pytest.raises(LscInputError, match="unknown opcode 0x7f"):
        isa.decode(bytes([0x7F]) + bytes(31), 5)
    raw = bytearray(isa.encode(isa.make("END")))
    raw[31] = 1
    with pytest.raises(LscInputError, match="reserved bits"):
        isa.decode(bytes(raw))
    with pytest.raises(LscInputError, match="not a multiple"):
        isa.decode_stream(bytes(33))


def test_check_rejects_out_of_bank_and_out_of_region():
    banks = (1024, 1024, 64)
    conv = isa.make("CONV", kh=3, kw=3, stride_h=1, stride_w=1, pad_t=1, pad_b=1, pad_l=1, pad_r=1,
                    in_h=8, in_w=8, in_c=8, out_c=4, out_h=8, out_w=8, out_addr=512)
    isa.check(conv, 0, banks, [], [])
    conv.f["in_c"] = 32
    with pytest.raises(LscInputError, match="outside its bank"):
        isa.check(conv, 1, banks, [], [])
    conv.f["in_c"], conv.f["out_h"] = 8, 7
    with pytest.raises(LscInputError, match="does not follow"):
        isa.check(conv, 2, banks, [], [])
    load = isa.make("LOAD", bank=0, ddr_addr=100, bank_addr=0, count=2, length=10, ddr_stride=20, bank_stride=10)
    isa.check(load, 3, banks, [(100, 130)], [])
    with pytest.raises(LscInputError, match="may read"):
        isa.check(load, 4, banks, [(100, 129)], [])
    save = isa.make("SAVE", bank=0, ddr_addr=100, bank_addr=0, count=1, length=10, ddr_stride=10, bank_stride=10)
    with pytest.raises(LscInputError, match="may write"):
        isa.check(save, 5, banks, [(0, 1000)], [(0, 50)])


def test_asm_lists_every_opcode():
    for op in isa.OPCODES:
        assert isa.asm(_sample(op)).startswith(op)


def test_docs_field_table_matches_encode_table():
    text = DOC.read_text()
    rows = set(re.findall(r"^\| (\w+) \| (\w+) \| (\d) \| (\d+)\.\.(\d+) \| (yes|no) \|", text, re.M))
    want = set()
    for op, fields in isa.FIELDS.items():
        for name, w, lsb, width, signed in fields:
            want.add((op, name, str(w), str(lsb), str(lsb + width - 1), "yes" if signed else "no"))
    assert want == rows
    for op, code in isa.OPCODES.items():
        assert f"| {op} | 0x{code:02x} |" in text
