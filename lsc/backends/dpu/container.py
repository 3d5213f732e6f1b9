"""The .xmodel container: write, read and validate (docs/xmodel-format.md).

Layout (little-endian, no gaps): a 32-byte header, a table of ``n_sections`` 32-byte
entries, then the sections back to back in table order. The header CRC32 covers the
header's first 28 bytes and the whole table; each table entry carries its section's CRC32.
So every byte of a file is covered by a checksum. JSON sections are UTF-8 with sorted keys
and no whitespace; nothing depends on time or dict order, so one compile gives the same bytes.

``read`` validates everything and raises LscInputError with a one-line message naming the
first problem; it never trusts a size or offset before checking it against the file.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass

from lsc.backends.dpu import hazards, isa
from lsc.errors import LscInputError

MAGIC = b"LSCXMDL\x00"
VERSION = (2, 0)                             # 2.0: dependency tokens (docs/xmodel-format.md)
HEADER = struct.Struct("<8sHHIQII")          # magic, major, minor, n_sections, file_size, flags, crc
ENTRY = struct.Struct("<IIQQII")             # type, reserved, offset, size, crc32, reserved
SECTION_TYPES = {1: "META", 2: "SUBGRAPHS", 3: "INSTR", 4: "PARAMS", 5: "MEMPLAN", 6: "IOMAP", 7: "CPU_ONNX"}
SECTION_IDS = {v: k for k, v in SECTION_TYPES.items()}
JSON_SECTIONS = ("META", "SUBGRAPHS", "MEMPLAN", "IOMAP")
MAX_ARENA = 1 << 31                          # refuse to allocate arenas above 2 GiB
assert HEADER.size == 32 and ENTRY.size == 32


def dumps(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def write(sections: dict[str, bytes | dict | list]) -> bytes:
    """Serialize ``sections`` (name → bytes, or JSON-able for the JSON sections)."""
    names = [n for n in SECTION_TYPES.values() if n in sections]
    blobs = [sections[n] if isinstance(sections[n], (bytes, bytearray)) else dumps(sections[n]) for n in names]
    off = HEADER.size + ENTRY.size * len(names)
    table = b""
    for name, blob in zip(names, blobs):
        table += ENTRY.pack(SECTION_IDS[name], 0, off, len(blob), zlib.crc32(blob), 0)
        off += len(blob)
    head = HEADER.pack(MAGIC, VERSION[0], VERSION[1], len(names), off, 0, 0)[:28]
    crc = zlib.crc32(head + table)
    return head + struct.pack("<I", crc) + table + b"".join(bytes(b) for b in blobs)


@dataclass
class XModel:
    meta: dict
    subgraphs: list
    instr_bytes: bytes
    instrs: list
    params: bytes
    memplan: dict
    iomap: dict
    cpu_onnx: bytes
    checksums: dict
    size: int
    section_sizes: dict = None

    def region(self, name: str) -> tuple[int, int]:
        for r in self.memplan["regions"]:
            if r["name"] == name:
                return r["offset"], r["size"]
        raise LscInputError(f"memory plan has no region {name}")


def _fail(msg: str) -> LscInputError:
    return LscInputError(f"invalid xmodel: {msg}")


def _int(v, what: str, lo: int = 0, hi: int = 1 << 40) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise _fail(f"{what} must be an integer in [{lo}, {hi}], got {v!r:.40}")
    return v


def _get(d, key: str, what: str, typ=None):
    if not isinstance(d, dict) or key not in d:
        raise _fail(f"{what} lacks {key!r}")
    v = d[key]
    if typ is not None and not isinstance(v, typ):
        raise _fail(f"{what}.{key} must be {typ.__name__ if isinstance(typ, type) else typ}")
    return v


def section_bytes(data: bytes) -> dict[str, bytes]:
    """Section name → raw bytes as the table of a well-formed container lists them (no
    checks: for tools that edit and reseal a container, e.g. fuzzing and fault injection)."""
    n = struct.unpack_from("<I", data, 12)[0]
    out = {}
    for i in range(n):
        typ, _, off, size, _, _ = ENTRY.unpack_from(data, HEADER.size + ENTRY.size * i)
        out[SECTION_TYPES[typ]] = data[off:off + size]
    return out


def read(data: bytes) -> XModel:
    """Parse and validate an xmodel; LscInputError (one line) on anything wrong."""
    try:
        return _read(bytes(data))
    except LscInputError as exc:
        if str(exc).startswith("invalid xmodel"):
            raise
        raise _fail(str(exc)) from exc
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RecursionError, OverflowError) as exc:
        raise _fail(f"malformed content ({type(exc).__name__}: {str(exc)[:80]})") from exc


def _read(data: bytes) -> XModel:
    if len(data) < HEADER.size:
        raise _fail(f"truncated: {len(data)} bytes, shorter than the 32-byte header")
    magic, major, minor, n, fsize, flags, crc = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise _fail("bad magic (not an lsc xmodel)")
    if major != VERSION[0]:
        raise _fail(f"format version {major}.{minor} is not supported (reader is {VERSION[0]}.{VERSION[1]})")
    if fsize != len(data):
        raise _fail(f"truncated or padded: header says {fsize} bytes, file has {len(data)}")
    if not 1 <= n <= len(SECTION_TYPES):
        raise _fail(f"section count {n} outside [1, {len(SECTION_TYPES)}]")
    tend = HEADER.size + ENTRY.size * n
    if tend > len(data):
        raise _fail("section table runs past the end of the file")
    if flags != 0:
        raise _fail(f"unknown header flags 0x{flags:x}")
    if zlib.crc32(data[:28] + data[HEADER.size:tend]) != crc:
        raise _fail("header/section-table checksum mismatch")
    sections: dict[str, bytes] = {}
    checks = {}
    pos = tend
    for i in range(n):
        typ, r0, off, size, scrc, r1 = ENTRY.unpack_from(data, HEADER.size + ENTRY.size * i)
        name = SECTION_TYPES.get(typ)
        if name is None:
            raise _fail(f"section {i} has unknown type {typ}")
        if name in sections:
            raise _fail(f"section {name} appears twice")
        if r0 or r1:
            raise _fail(f"section {name}: reserved table fields are not zero")
        if off != pos or off + size > len(data):
            raise _fail(f"section {name}: bounds [{off}, {off + size}) are not contiguous within the file")
        blob = data[off:off + size]
        if zlib.crc32(blob) != scrc:
            raise _fail(f"section {name}: checksum mismatch")
        sections[name] = blob
        checks[name] = f"{scrc:08x}"
        pos = off + size
    if pos != len(data):
        raise _fail(f"{len(data) - pos} trailing bytes after the last section")
    for name in SECTION_TYPES.values():
        if name not in sections:
            raise _fail(f"section {name} is missing")
    js = {}
    for name in JSON_SECTIONS:
        try:
            js[name] = json.loads(sections[name].decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise _fail(f"section {name} is not valid UTF-8 JSON ({type(exc).__name__})") from exc
    xm = XModel(js["META"], js["SUBGRAPHS"], sections["INSTR"], [], sections["PARAMS"], js["MEMPLAN"],
                js["IOMAP"], sections["CPU_ONNX"], checks, len(data), {k: len(v) for k, v in sections.items()})
    _validate(xm)
    return xm


def banks_of(meta: dict) -> tuple[int, int, int]:
    b = _get(meta, "banks", "META", dict)
    return (_int(_get(b, "fmap", "META.banks"), "META.banks.fmap", 1, 1 << 20),
            _int(_get(b, "wgt", "META.banks"), "META.banks.wgt", 1, 1 << 20),
            _int(_get(b, "bias", "META.banks"), "META.banks.bias", 1, 1 << 16))


def dw_bank_of(meta: dict) -> int | None:
    """META.banks.dw_wgt: the depthwise weight bank DWCONV weights must fit (None: not stated,
    the whole WGT bank)."""
    b = _get(meta, "banks", "META", dict)
    return _int(b["dw_wgt"], "META.banks.dw_wgt", 1, 1 << 20) if "dw_wgt" in b else None


def access_ranges(xm: XModel) -> tuple[list, list]:
    (po, ps), (io, isz), (wo, ws) = xm.region("PARAM"), xm.region("IO"), xm.region("WORK")
    return [(po, po + ps), (io, io + isz), (wo, wo + ws)], [(io, io + isz), (wo, wo + ws)]


def _validate(xm: XModel) -> None:
    meta, mp = xm.meta, xm.memplan
    if not isinstance(meta, dict) or _get(meta, "format", "META") != "lsc-xmodel":
        raise _fail("META.format is not 'lsc-xmodel'")
    banks = banks_of(meta)
    regions = _get(mp, "regions", "MEMPLAN", list)
    names = [_get(r, "name", "MEMPLAN.regions[]", str) for r in regions]
    if names != ["INSTR", "PARAM", "IO", "WORK"]:
        raise _fail(f"MEMPLAN regions must be INSTR, PARAM, IO, WORK in order, got {names}")
    end = 0
    for r in regions:
        o = _int(_get(r, "offset", "MEMPLAN region"), f"region {r['name']} offset", 0, MAX_ARENA)
        s = _int(_get(r, "size", "MEMPLAN region"), f"region {r['name']} size", 0, MAX_ARENA)
        if o < end or o + s > MAX_ARENA:
            raise _fail(f"region {r['name']} overlaps the previous one or exceeds the arena limit")
        end = o + s
    if _int(_get(mp, "arena_size", "MEMPLAN"), "MEMPLAN.arena_size", 0, MAX_ARENA) != end:
        raise _fail("MEMPLAN.arena_size does not match the regions")
    if xm.region("INSTR")[1] != len(xm.instr_bytes):
        raise _fail("INSTR region size differs from the instruction section")
    if xm.region("PARAM")[1] != len(xm.params):
        raise _fail("PARAM region size differs from the parameter section")
    xm.instrs = isa.decode_stream(xm.instr_bytes)
    readable, writable = access_ranges(xm)
    dw = dw_bank_of(meta)
    for i, ins in enumerate(xm.instrs):
        isa.check(ins, i, banks, readable, writable, dw)
    hazards.check(xm.instrs)
    tensors = {}
    for t in _get(mp, "tensors", "MEMPLAN", list):
        name = _get(t, "name", "MEMPLAN.tensors[]", str)
        region = _get(t, "region", f"tensor {name}", str)
        if region not in ("IO", "WORK"):
            raise _fail(f"tensor {name} in region {region!r}; tensors live in IO or WORK")
        shape = _get(t, "shape_hwc", f"tensor {name}", list)
        if len(shape) != 3:
            raise _fail(f"tensor {name}: shape_hwc needs 3 dims")
        h, w, c = (_int(d, f"tensor {name} dim", 1, 1 << 16) for d in shape)
        stride = _int(_get(t, "pixel_stride", f"tensor {name}"), f"tensor {name} pixel_stride", c, 1 << 24)
        off = _int(_get(t, "offset", f"tensor {name}"), f"tensor {name} offset", 0, MAX_ARENA)
        _int(_get(t, "fix_pos", f"tensor {name}"), f"tensor {name} fix_pos", -64, 64)
        ro, rs = xm.region(region)
        if off < ro or off + (h * w - 1) * stride + c > ro + rs:
            raise _fail(f"tensor {name} lies outside region {region}")
        tensors[name] = t
    sgs = xm.subgraphs
    if not isinstance(sgs, list) or not sgs:
        raise _fail("SUBGRAPHS must be a non-empty list")
    n_instr = len(xm.instrs)
    for k, sg in enumerate(sgs):
        dev = _get(sg, "device", f"subgraph {k}", str)
        if _int(_get(sg, "order", f"subgraph {k}"), f"subgraph {k} order", 0, 1 << 20) != k:
            raise _fail(f"subgraph {k} has order {sg['order']}; subgraphs must be listed in execution order")
        if dev == "DPU":
            s0 = _int(_get(sg, "instr_start", f"subgraph {k}"), f"subgraph {k} instr_start", 0, n_instr)
            cnt = _int(_get(sg, "instr_count", f"subgraph {k}"), f"subgraph {k} instr_count", 1, n_instr - s0)
            if xm.instrs[s0 + cnt - 1].op != "END":
                raise _fail(f"subgraph {k}: its instruction range does not end with END")
            for e in _get(sg, "entries", f"subgraph {k}", list) + _get(sg, "exits", f"subgraph {k}", list):
                if _get(e, "tensor", f"subgraph {k} I/O", str) not in tensors:
                    raise _fail(f"subgraph {k} names tensor {e['tensor']!r} absent from the memory plan")
                _get(e, "name", f"subgraph {k} I/O", str)
            for la in _get(sg, "layers", f"subgraph {k}", list):
                a = _int(_get(la, "first_instr", "layer"), "layer first_instr", s0, s0 + cnt)
                _int(_get(la, "n_instr", "layer"), "layer n_instr", 0, s0 + cnt - a)
                if _get(la, "output", "layer", str) not in tensors:
                    raise _fail(f"layer {la.get('name')!r} output absent from the memory plan")
        elif dev == "CPU":
            o = _int(_get(sg, "onnx_offset", f"subgraph {k}"), f"subgraph {k} onnx_offset", 0, len(xm.cpu_onnx))
            _int(_get(sg, "onnx_size", f"subgraph {k}"), f"subgraph {k} onnx_size", 1, len(xm.cpu_onnx) - o)
            for key in ("inputs", "outputs"):
                if not all(isinstance(x, str) for x in _get(sg, key, f"subgraph {k}", list)):
                    raise _fail(f"subgraph {k}.{key} must be a list of names")
            _check_onnx(cpu_model_bytes(xm, sg), k, sg)
        else:
            raise _fail(f"subgraph {k} has device {dev!r}; expected DPU or CPU")
    available = {_get(v, "name", "IOMAP.inputs[]", str) for v in _get(xm.iomap, "inputs", "IOMAP", list)}
    for k, sg in enumerate(sgs):
        reads = [e["name"] for e in sg["entries"]] if sg["device"] == "DPU" else sg["inputs"]
        missing = [r for r in reads if r not in available]
        if missing:
            raise _fail(f"subgraph {k} reads {missing[0]!r}, which no input or earlier subgraph provides")
        available.update(e["name"] for e in sg["exits"]) if sg["device"] == "DPU" else available.update(sg["outputs"])
    for v in _get(xm.iomap, "outputs", "IOMAP", list):
        if _get(v, "name", "IOMAP.outputs[]", str) not in available:
            raise _fail(f"graph output {v['name']!r} is produced by no subgraph")
    for key in ("inputs", "outputs"):
        for v in _get(xm.iomap, key, "IOMAP", list):
            _get(v, "name", f"IOMAP.{key}[]", str)
            if not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 1 << 24
                       for d in _get(v, "shape", f"IOMAP.{key}[]", list)):
                raise _fail(f"IOMAP.{key}: shape of {v['name']!r} must be integers in [0, 2^24]")
            if _get(v, "dtype", f"IOMAP.{key}[]", int) not in IO_DTYPES:
                raise _fail(f"IOMAP.{key}: dtype of {v['name']!r} is {v['dtype']!r}; expected an "
                            f"ONNX element type of {sorted(IO_DTYPES)}")
    _validate_consumer_fields(xm, tensors)


MAX_PARALLELISM = 4096
# ONNX element types a graph input/output may have: FLOAT, UINT8, INT8, INT32, INT64, BOOL,
# FLOAT16, DOUBLE (what the simulator's host side and lsc.data.feeds read and write).
IO_DTYPES = frozenset({1, 2, 3, 6, 7, 9, 10, 11})


def parallelism_of(meta: dict) -> tuple[int, int, int]:
    """META.parallelism → (pp, icp, ocp); an absent entry or key takes the B4096 value
    (8, 16, 16), a present one must be an integer in [1, MAX_PARALLELISM]."""
    par = meta.get("parallelism", {})
    if not isinstance(par, dict):
        raise _fail(f"META.parallelism must be an object with pp, icp, ocp, got {par!r:.40}")
    return tuple(_int(par.get(k, d), f"META.parallelism.{k}", 1, MAX_PARALLELISM)
                 for k, d in (("pp", 8), ("icp", 16), ("ocp", 16)))


#: META.timing keys (what the cycle model was run with; lsc.backends.dpu.arch.Arch.timing).
TIMING_KEYS = ("clock_mhz", "ddr_gbps", "misc_pixel_parallel", "ddr_burst_bytes", "instruction_overhead_cycles")


def timing_of(meta: dict) -> dict:
    """META.timing (optional): each present key a positive number."""
    t = meta.get("timing", {})
    if not isinstance(t, dict) or set(t) - set(TIMING_KEYS):
        raise _fail(f"META.timing must be an object with keys among {', '.join(TIMING_KEYS)}")
    for k, v in t.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1e9:
            raise _fail(f"META.timing.{k} must be a positive number, got {v!r:.40}")
    return t


def _opt_str(d: dict, key: str, what: str) -> None:
    if key in d and not isinstance(d[key], str):
        raise _fail(f"{what}.{key} must be a string, got {d[key]!r:.40}")


def _validate_consumer_fields(xm: XModel, tensors: dict) -> None:
    """Every field that inspect, the simulator, diff and the cycle model read beyond what
    ``_validate`` already checked: types, ranges, required keys and cross-references."""
    meta, mp = xm.meta, xm.memplan
    parallelism_of(meta)
    timing_of(meta)
    for key in ("target", "rounding", "hardswish", "schedule"):
        _opt_str(meta, key, "META")
    for key in ("peak_workspace_bytes", "sum_activation_bytes"):
        _int(_get(mp, key, "MEMPLAN"), f"MEMPLAN.{key}", 0, 1 << 40)
    for name, t in tensors.items():
        live = _get(t, "live", f"tensor {name}")
        if live is not None and not (isinstance(live, list) and len(live) == 2
                                     and all(isinstance(x, int) and not isinstance(x, bool) for x in live)):
            raise _fail(f"tensor {name}: live must be null or [first, last] instruction indices")
    ids: set[int] = set()
    known: set = set()        # tensors written so far: DPU entries and layer outputs
    for k, sg in enumerate(xm.subgraphs):
        _get(sg, "name", f"subgraph {k}", str)
        if sg["device"] == "CPU":
            continue
        for e in sg["exits"]:
            if "raw" in e and not isinstance(e["raw"], bool):
                raise _fail(f"subgraph {k} exit {e['name']!r}: raw must be true or false")
        known.update(e["tensor"] for e in sg["entries"])
        for j, la in enumerate(sg["layers"]):
            what = f"subgraph {k} layer {j}"
            lid = _int(_get(la, "id", what), f"{what} id", 0, (1 << 16) - 1)
            if lid in ids:
                raise _fail(f"{what}: layer id {lid} appears twice")
            ids.add(lid)
            _get(la, "name", what, str)
            _get(la, "kind", what, str)
            for t in _get(la, "inputs", what, list):
                if not isinstance(t, str) or t not in tensors:
                    raise _fail(f"{what} reads tensor {t!r:.60}, absent from the memory plan")
                if t not in known:
                    raise _fail(f"{what} reads tensor {t!r:.60}, which no DPU entry or earlier "
                                f"layer writes")
            known.add(la.get("output"))


def _check_onnx(raw: bytes, k: int, sg: dict) -> None:
    import onnx
    try:
        model = onnx.load_from_string(raw)
        onnx.checker.check_model(model)
    except Exception as exc:                      # noqa: BLE001 - protobuf/checker raise many types
        raise _fail(f"CPU subgraph {k} is not a valid ONNX model ({type(exc).__name__})") from exc
    names_in = [v.name for v in model.graph.input]
    names_out = [v.name for v in model.graph.output]
    if names_in != sg["inputs"] or names_out != sg["outputs"]:
        raise _fail(f"CPU subgraph {k}: its ONNX inputs/outputs differ from the subgraph table")


def cpu_model_bytes(xm: XModel, sg: dict) -> bytes:
    return xm.cpu_onnx[sg["onnx_offset"]:sg["onnx_offset"] + sg["onnx_size"]]
