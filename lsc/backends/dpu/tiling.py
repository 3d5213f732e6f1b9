"""DPU layers → instructions, tiled so every tile fits the on-chip banks.

Preconditions: ``views`` gives every DPU tensor its root buffer, channel offset and pixel
stride (memory_plan.concat_views); addresses inside root buffers are symbolic here and
resolved by the memory plan.

Tiling per layer (FMAP, WGT, BIAS = bank sizes):
- conv / dwconv / deconv: output channels in chunks of ``oc_t`` whose weights fit WGT (for
  depthwise the 32 KiB depthwise budget) and whose biases fit BIAS, a multiple of OCP (ICP
  for depthwise) where possible; inside a chunk, output
  row bands of ``rb`` rows where ``input rows(rb) · W · ic + rb · OW · oc_t <= FMAP``
  (input rows(rb) = (rb − 1)·stride + kernel). Bands are balanced (equal sizes but the last).
  Order: chunk outer (weights loaded once per chunk), band inner.
- pool / upsample: channel chunks and row bands the same way (an upsampling factor above the
  fh/fw field runs as two UPSAMPLE passes through FMAP).
- pad (zero Pad of H/W): zero border rows SAVEd from zeros in PARAM; the other rows staged in
  FMAP bands as [zeros | input row | zeros] and SAVEd whole (LOAD/SAVE only).
- elew: runs of whole pixels, all channels; ``3 · pixels · C (+ C broadcast) <= FMAP``; a
  constant operand (scalar / per-channel) is LOADed from PARAM into the broadcast slot.
- act (standalone activation): runs of whole pixels; ``2 · pixels · C <= FMAP``.
- concat: nothing where the inputs were placed into the output's channel slices
  (addressing); otherwise LOAD/SAVE copies in pixel runs.
Each tile: LOAD input(s) to its FMAP slot, compute, SAVE the output tile; the output tile
sits right after the input tile(s) in the slot (16-byte aligned).

Double buffering (``double_buffer``, the default; docs/isa.md "Engines and dependency
tokens"): a layer whose smallest tile fits half of FMAP tiles against half the bank and its
tiles alternate between the two halves (ping-pong), so the next tile's LOAD touches other
bytes than the current tile's compute and SAVE; otherwise its tiles use the whole bank.
Weights and biases likewise: a chunk whose weights fit half of WGT (depthwise: half of the
depthwise budget) alternates halves, so the next chunk's or layer's weights load while the
current ones are in use; a layer whose weights fit the whole bank but not half takes the
whole bank in one chunk; larger layers run in chunks of half the bank. Program order is the
same as without double buffering; the dependency tokens (``hazards.assign_tokens``, after
the memory plan resolved the arena addresses) let the engines overlap where bytes allow.
With ``double_buffer=False`` every tile uses the bank from offset 0 (the serial schedule:
its tokens order each tile after the previous one).
"""

from __future__ import annotations

from dataclasses import dataclass

from itertools import zip_longest

from lsc.backends.dpu import isa
from lsc.backends.dpu.arch import Arch
from lsc.backends.dpu.capability import upsample_passes
from lsc.backends.dpu.layers import (ActLayer, ConcatLayer, ConvLayer, ElewLayer, Layer, PadLayer, PoolLayer,
                                     UpsampleLayer)
from lsc.backends.dpu.lowering import TensorInfo
from lsc.errors import LscInputError


@dataclass(frozen=True)
class View:
    """Where a DPU tensor's bytes are: ``root`` buffer, channel offset, pixel stride (bytes)."""

    root: str
    chan_off: int
    stride: int


@dataclass
class Ref:
    """A symbolic arena address: ``kind`` "T" (root buffer) or "P" (parameter blob)."""

    kind: str
    name: str
    offset: int


def _a16(n: int) -> int:
    return (n + 15) // 16 * 16


class Tiler:
    def __init__(self, arch: Arch, tensors: dict[str, TensorInfo], views: dict[str, View], rounding: int,
                 double_buffer: bool = True):
        self.arch = arch
        self.T = tensors
        self.V = views
        self.rnd = rounding
        self.double_buffer = double_buffer
        self.instrs: list[isa.Instr] = []
        self.refs: list[Ref | None] = []
        self._slot = {"FMAP": 0, "WGT": 0, "DW": 0, "BIAS": 0}

    # ----------------------------------------------------------------- bank slots
    def _cap(self, fits) -> int:
        """FMAP bytes one tile of a layer may use: half the bank when double buffering and
        ``fits(half)`` (the layer's smallest tile fits half), else the whole bank."""
        half = self.arch.fmap_bank_bytes // 2
        return half if self.double_buffer and fits(half) else self.arch.fmap_bank_bytes

    def _base(self, bank: str, size: int, cap: int) -> int:
        """Offset of the next tile in ``bank`` (``size`` bytes): the other half than the
        previous tile's when ``cap`` is half of ``size``, else 0."""
        if cap * 2 != size:
            return 0
        k = self._slot[bank]
        self._slot[bank] ^= 1
        return k * cap

    def _param_slot(self, bank: str, size: int, nbytes: int) -> int:
        """Bank offset of one chunk's weights or biases (ping-pong halves when they fit half)."""
        half = size // 2 // 16 * 16
        cap = half if self.double_buffer and nbytes <= half else size
        return self._base(bank, 2 * half, cap) if cap == half else 0

    def _chunk(self, total: int, per_oc: int, budget: int, align: int) -> int:
        """Output channels per weight chunk: all of them when their weights fit ``budget``
        (``_param_slot`` then puts them in a half when they fit one); else as many as fit half
        the budget when double buffering (the chunks ping-pong), or the whole budget, rounded
        down to a multiple of ``align`` (the engine's channel parallelism: no partial channel
        tile but the last) where at least that many fit."""
        if total * per_oc <= budget:
            return total
        cap = budget // 2 if self.double_buffer and budget // 2 >= per_oc else budget
        n = cap // per_oc
        return n - n % align if n >= align else n

    # ----------------------------------------------------------------- moves
    def _emit(self, ins: isa.Instr, ref: Ref | None = None) -> None:
        self.instrs.append(ins)
        self.refs.append(ref)

    def move_tensor(self, op: str, lid: int, name: str, p0: int, npix: int, c0: int, nc: int, bank_addr: int):
        """LOAD/SAVE pixels [p0, p0+npix), channels [c0, c0+nc) of tensor ``name``."""
        v = self.V[name]
        off = p0 * v.stride + v.chan_off + c0
        ref = Ref("T", v.root, off)
        if nc == v.stride:
            self._emit(isa.make(op, layer=lid, bank=0, bank_addr=bank_addr, count=1, length=npix * nc,
                                ddr_stride=npix * nc, bank_stride=npix * nc), ref)
        else:
            self._emit(isa.make(op, layer=lid, bank=0, bank_addr=bank_addr, count=npix, length=nc,
                                ddr_stride=v.stride, bank_stride=nc), ref)

    def load_param(self, lid: int, bank: int, key: str, offset: int, nbytes: int, bank_addr: int = 0):
        self._emit(isa.make("LOAD", layer=lid, bank=bank, bank_addr=bank_addr, count=1, length=nbytes,
                            ddr_stride=nbytes, bank_stride=nbytes), Ref("P", key, offset))

    def _rnd(self, L: Layer) -> int:
        """A layer whose quantized.onnx spells DPU_ROUND (a tie-break Add, a spelled hard
        activation) keeps rnd 0."""
        return 0 if L.tie_break else self.rnd

    # ----------------------------------------------------------------- layers
    def layer(self, lid: int, L: Layer) -> None:
        getattr(self, "_" + L.kind)(lid, L)

    def _bands(self, oh: int, fits) -> list[tuple[int, int]]:
        rb = 0
        for r in range(1, oh + 1):
            if fits(r):
                rb = r
            else:
                break
        if rb == 0:
            return []
        n = -(-oh // rb)
        rb = -(-oh // n)
        return [(r0, min(oh, r0 + rb)) for r0 in range(0, oh, rb)]

    def _conv(self, lid: int, L: Layer) -> None:
        self._convlike(lid, L, depthwise=False)

    def _dwconv(self, lid: int, L: Layer) -> None:
        self._convlike(lid, L, depthwise=True)

    def _params(self, lid: int, L: Layer, c0: int, n: int, per_oc: int, depthwise: bool) -> tuple[int, int]:
        """LOAD one chunk's weights and biases into their slots; → (wgt_addr, bias_addr)."""
        A = self.arch
        wsize = A.dw_wgt_bytes if depthwise else A.wgt_bank_bytes
        waddr = self._param_slot("DW" if depthwise else "WGT", wsize, n * per_oc)
        baddr = self._param_slot("BIAS", A.bias_bank_bytes, 4 * n)
        self.load_param(lid, 1, f"{L.name}.w", c0 * per_oc, n * per_oc, waddr)
        self.load_param(lid, 2, f"{L.name}.b", c0 * 4, n * 4, baddr)
        return waddr, baddr

    def _convlike(self, lid: int, L: ConvLayer, depthwise: bool) -> None:
        A = self.arch
        x, y = self.T[L.inputs[0]], self.T[L.output]
        kh, kw, sh, sw = L.kh, L.kw, L.sh, L.sw
        pt, pb, pl, pr = L.pads
        per_oc = kh * kw * (1 if depthwise else x.c)
        wbudget = A.dw_wgt_bytes if depthwise else A.wgt_bank_bytes
        oc_t = min(self._chunk(y.c, per_oc, wbudget, A.icp if depthwise else A.ocp), A.bias_bank_bytes // 4)
        if oc_t < 1:
            raise LscInputError(f"layer {L.name!r}: weights of one output channel exceed the weight bank")
        chunks = [(c0, min(y.c, c0 + oc_t)) for c0 in range(0, y.c, oc_t)]
        for c0, c1 in chunks:
            n = c1 - c0
            ic_t = n if depthwise else x.c
            in_c0 = c0 if depthwise else 0

            def fits(r, cap, n=n, ic_t=ic_t):
                rows_in = min(x.h, (r - 1) * sh + kh)
                return _a16(rows_in * x.w * ic_t) + r * y.w * n <= cap
            cap = self._cap(lambda c: fits(1, c))
            bands = self._bands(y.h, lambda r: fits(r, cap))
            if not bands:
                raise LscInputError(f"layer {L.name!r}: one output row does not fit the feature-map bank")
            waddr, baddr = self._params(lid, L, c0, n, per_oc, depthwise)
            for r0, r1 in bands:
                y0, y1 = r0 * sh - pt, (r1 - 1) * sh - pt + kh
                a, b = max(0, y0), min(x.h, y1)
                ih = b - a
                base = self._base("FMAP", A.fmap_bank_bytes, cap)
                self.move_tensor("LOAD", lid, x.name, a * x.w, ih * x.w, in_c0, ic_t, base)
                out_addr = base + _a16(ih * x.w * ic_t)
                oh = r1 - r0
                self._emit(isa.make(
                    "DWCONV" if depthwise else "CONV", layer=lid, act=L.act, rnd=self._rnd(L),
                    in_addr=base, kh=kh, kw=kw, out_addr=out_addr, stride_h=sh, stride_w=sw,
                    pad_t=a - y0, pad_b=y1 - b, pad_l=pl, pad_r=pr, wgt_addr=waddr, bias_addr=baddr,
                    shift_cut=L.shift_cut, shift_bias=L.shift_bias, in_h=ih, in_w=x.w,
                    in_c=ic_t, out_c=n, out_h=oh, out_w=y.w, act_pos=L.act_pos))
                self.move_tensor("SAVE", lid, y.name, r0 * y.w, oh * y.w, c0, n, out_addr)

    def _deconv(self, lid: int, L: ConvLayer) -> None:
        A = self.arch
        x, y = self.T[L.inputs[0]], self.T[L.output]
        kh, kw = L.kh, L.kw
        per_oc = kh * kw * x.c
        oc_t = min(self._chunk(y.c, per_oc, A.wgt_bank_bytes, A.ocp), A.bias_bank_bytes // 4)
        if oc_t < 1:
            raise LscInputError(f"layer {L.name!r}: weights of one output channel exceed the weight bank")
        for c0 in range(0, y.c, oc_t):
            n = min(y.c, c0 + oc_t) - c0

            def fits(r, cap, n=n):
                return _a16(r * x.w * x.c) + r * kh * y.w * n <= cap
            cap = self._cap(lambda c: fits(1, c))
            bands = self._bands(x.h, lambda r: fits(r, cap))
            if not bands:
                raise LscInputError(f"layer {L.name!r}: one input row does not fit the feature-map bank")
            waddr, baddr = self._params(lid, L, c0, n, per_oc, False)
            for r0, r1 in bands:
                ih = r1 - r0
                base = self._base("FMAP", A.fmap_bank_bytes, cap)
                self.move_tensor("LOAD", lid, x.name, r0 * x.w, ih * x.w, 0, x.c, base)
                out_addr = base + _a16(ih * x.w * x.c)
                self._emit(isa.make(
                    "DECONV", layer=lid, act=L.act, rnd=self._rnd(L), in_addr=base, kh=kh, kw=kw,
                    out_addr=out_addr, stride_h=kh, stride_w=kw, wgt_addr=waddr, bias_addr=baddr,
                    shift_cut=L.shift_cut, shift_bias=L.shift_bias, in_h=ih, in_w=x.w,
                    in_c=x.c, out_c=n, out_h=ih * kh, out_w=y.w, act_pos=L.act_pos))
                self.move_tensor("SAVE", lid, y.name, r0 * kh * y.w, ih * kh * y.w, c0, n, out_addr)

    def _pool(self, lid: int, L: PoolLayer) -> None:
        A = self.arch
        x, y = self.T[L.inputs[0]], self.T[L.output]
        kh, kw, sh, sw = L.kh, L.kw, L.sh, L.sw
        pt, pb, pl, pr = L.pads

        def fits(r, n, cap):
            return _a16(min(x.h, (r - 1) * sh + kh) * x.w * n) + r * y.w * n <= cap
        cap = self._cap(lambda c: fits(1, 1, c))
        c_t = x.c
        while c_t >= 1 and not fits(1, c_t, cap):
            c_t //= 2
        if c_t < 1:
            raise LscInputError(f"layer {L.name!r}: one pooling window row does not fit the feature-map bank")
        for c0 in range(0, x.c, c_t):
            n = min(x.c, c0 + c_t) - c0
            for r0, r1 in self._bands(y.h, lambda r, n=n: fits(r, n, cap)):
                y0, y1 = r0 * sh - pt, (r1 - 1) * sh - pt + kh
                a, b = max(0, y0), min(x.h, y1)
                ih = b - a
                base = self._base("FMAP", A.fmap_bank_bytes, cap)
                self.move_tensor("LOAD", lid, x.name, a * x.w, ih * x.w, c0, n, base)
                out_addr = base + _a16(ih * x.w * n)
                self._emit(isa.make(
                    "POOL", layer=lid, mode=L.mode, rnd=self._rnd(L), in_addr=base, stride_h=sh, stride_w=sw,
                    out_addr=out_addr, pad_t=a - y0, pad_b=y1 - b, pad_l=pl, pad_r=pr, kh=kh, kw=kw,
                    shift=L.shift, mult=L.mult, in_h=ih, in_w=x.w, c=n, out_h=r1 - r0, out_w=y.w))
                self.move_tensor("SAVE", lid, y.name, r0 * y.w, (r1 - r0) * y.w, c0, n, out_addr)

    def _upsample(self, lid: int, L: UpsampleLayer) -> None:
        """Channel chunks (halving until one input row's output fits, as for pooling), then
        row bands: a 1x1 → HxW broadcast (additive attention) replicates one row fh times. A
        factor above the fh/fw field's maximum runs as two UPSAMPLE passes through FMAP
        (capability.upsample_passes, the rule resize_max_factor checks)."""
        A = self.arch
        x, y = self.T[L.inputs[0]], self.T[L.output]
        lim = isa.field_max("UPSAMPLE", "fh")
        ph, pw = upsample_passes(L.fh, lim), upsample_passes(L.fw, lim)
        if ph is None or pw is None:
            raise LscInputError(f"layer {L.name!r}: upsampling {L.fh}x{L.fw} is no product of two factors <= {lim}")
        passes = list(zip_longest(ph, pw, fillvalue=1))

        def tile(r: int, n: int) -> int:
            total, h, w = _a16(r * x.w * n), r, x.w
            for a, b in passes[:-1]:
                h, w = h * a, w * b
                total += _a16(h * w * n)
            return total + r * L.fh * y.w * n
        cap = self._cap(lambda c: tile(1, 1) <= c)
        c_t = x.c
        while c_t >= 1 and tile(1, c_t) > cap:
            c_t //= 2
        if c_t < 1:
            raise LscInputError(f"layer {L.name!r}: one row does not fit the feature-map bank")
        for c0 in range(0, x.c, c_t):
            n = min(x.c, c0 + c_t) - c0
            for r0, r1 in self._bands(x.h, lambda r, n=n: tile(r, n) <= cap):
                ih = r1 - r0
                base = self._base("FMAP", A.fmap_bank_bytes, cap)
                self.move_tensor("LOAD", lid, x.name, r0 * x.w, ih * x.w, c0, n, base)
                addr, h, w = base, ih, x.w
                for a, b in passes:
                    out_addr = addr + _a16(h * w * n)
                    self._emit(isa.make("UPSAMPLE", layer=lid, in_addr=addr, out_addr=out_addr, fh=a,
                                        fw=b, in_h=h, in_w=w, c=n))
                    addr, h, w = out_addr, h * a, w * b
                self.move_tensor("SAVE", lid, y.name, r0 * L.fh * y.w, ih * L.fh * y.w, c0, n, addr)

    def _pad(self, lid: int, L: PadLayer) -> None:
        """Zero padding by copies: each zero border row is SAVEd from a zero row LOADed from the
        layer's PARAM zeros; the other rows are staged in FMAP in bands as [zeros | input row |
        zeros] (zeros LOADed from PARAM, the input rows LOADed beside them) and SAVEd whole."""
        A = self.arch
        x, y = self.T[L.inputs[0]], self.T[L.output]
        t, b, left, right = L.pads
        c, row = y.c, y.w * y.c
        zkey = f"{L.name}.w"
        if row > A.fmap_bank_bytes:
            raise LscInputError(f"layer {L.name!r}: one padded row does not fit the feature-map bank")
        cap = self._cap(lambda cp: row <= cp)
        if t or b:
            base = self._base("FMAP", A.fmap_bank_bytes, cap)
            self.load_param(lid, 0, zkey, 0, row, base)
            for r in list(range(t)) + list(range(t + x.h, y.h)):
                self.move_tensor("SAVE", lid, y.name, r * y.w, y.w, 0, c, base)
        for r0, r1 in self._bands(x.h, lambda r: r * row <= cap):
            n = r1 - r0
            base = self._base("FMAP", A.fmap_bank_bytes, cap)
            for z0, width in ((0, left), ((left + x.w) * c, right)):
                if width:
                    self._emit(isa.make("LOAD", layer=lid, bank=0, bank_addr=base + z0, count=n, length=width * c,
                                        ddr_stride=width * c, bank_stride=row), Ref("P", zkey, 0))
            self._load_rows(lid, x, r0, n, base + left * c, row)
            self.move_tensor("SAVE", lid, y.name, (r0 + t) * y.w, n * y.w, 0, c, base)

    def _load_rows(self, lid: int, x: TensorInfo, r0: int, n: int, bank_addr: int, bank_stride: int) -> None:
        """LOAD rows [r0, r0+n) of ``x`` to FMAP rows ``bank_stride`` bytes apart."""
        v = self.V[x.name]
        if v.stride != x.c:
            for i in range(n):
                self.move_tensor("LOAD", lid, x.name, (r0 + i) * x.w, x.w, 0, x.c, bank_addr + i * bank_stride)
            return
        length = x.w * x.c
        self._emit(isa.make("LOAD", layer=lid, bank=0, bank_addr=bank_addr, count=n, length=length,
                            ddr_stride=length, bank_stride=bank_stride),
                   Ref("T", v.root, r0 * x.w * v.stride + v.chan_off))

    def _pixel_runs(self, npix: int, per_pix: int, extra: int = 0) -> tuple[int, list[tuple[int, int]]]:
        """(FMAP cap, runs of whole pixels) such that a run's ``per_pix`` bytes per pixel plus
        ``extra`` bytes (and 64 of alignment) fit the cap."""
        cap = self._cap(lambda cp: per_pix + extra + 64 <= cp)
        run = (cap - extra - 64) // per_pix
        run = min(run, (1 << 20) - 1)
        if run < 1:
            raise LscInputError("one pixel does not fit the feature-map bank")
        return cap, [(p0, min(npix, p0 + run)) for p0 in range(0, npix, run)]

    def _elew(self, lid: int, L: ElewLayer) -> None:
        const = L.const
        a, y = self.T[L.inputs[0]], self.T[L.output]
        b = None if const else self.T[L.inputs[1]]
        c = y.c
        bc = L.bcast
        cap, runs = self._pixel_runs(y.h * y.w, 3 * c, c if bc else 0)
        for p0, p1 in runs:
            n = (p1 - p0) * c
            a_addr = self._base("FMAP", self.arch.fmap_bank_bytes, cap)
            b_addr = a_addr + _a16(n)
            self.move_tensor("LOAD", lid, a.name, p0, p1 - p0, 0, c, a_addr)
            if const:
                self.load_param(lid, 0, f"{L.name}.w", 0, c, b_addr)
                out_addr = b_addr + _a16(c)
            elif bc:
                self.move_tensor("LOAD", lid, b.name, 0, 1, 0, c, b_addr)
                out_addr = b_addr + _a16(c)
            else:
                self.move_tensor("LOAD", lid, b.name, p0, p1 - p0, 0, c, b_addr)
                out_addr = b_addr + _a16(n)
            self._emit(isa.make("ELEW", layer=lid, kind=L.op, act=L.act, rnd=self._rnd(L), bcast=int(bc),
                                a_addr=a_addr, b_addr=b_addr, out_addr=out_addr, n=n, shift_a=L.shift_a,
                                shift_b=L.shift_b, shift_out=L.shift_out, c=c if bc else 0))
            self.move_tensor("SAVE", lid, y.name, p0, p1 - p0, 0, c, out_addr)

    def _act(self, lid: int, L: ActLayer) -> None:
        """Standalone activation: pixel runs of all channels, in place of a LOAD/ACT/SAVE triple."""
        x, y = self.T[L.inputs[0]], self.T[L.output]
        cap, runs = self._pixel_runs(y.h * y.w, 2 * y.c)
        for p0, p1 in runs:
            n = (p1 - p0) * y.c
            base = self._base("FMAP", self.arch.fmap_bank_bytes, cap)
            self.move_tensor("LOAD", lid, x.name, p0, p1 - p0, 0, x.c, base)
            out_addr = base + _a16(n)
            self._emit(isa.make("ACT", layer=lid, act=L.act, rnd=self._rnd(L), in_addr=base, out_addr=out_addr,
                                n=n, shift_in=L.shift_in, shift_cut=L.shift_cut, act_pos=L.act_pos))
            self.move_tensor("SAVE", lid, y.name, p0, p1 - p0, 0, y.c, out_addr)

    def _concat(self, lid: int, L: ConcatLayer) -> None:
        y = self.T[L.output]
        off = 0
        vy = self.V[y.name]
        for name in L.inputs:
            t = self.T[name]
            v = self.V[name]
            if not (v.root == vy.root and v.chan_off == vy.chan_off + off and v.stride == vy.stride):
                cap, runs = self._pixel_runs(t.h * t.w, t.c)
                for p0, p1 in runs:
                    base = self._base("FMAP", self.arch.fmap_bank_bytes, cap)
                    self.move_tensor("LOAD", lid, name, p0, p1 - p0, 0, t.c, base)
                    self.move_tensor("SAVE", lid, y.name, p0, p1 - p0, off, t.c, base)
            off += t.c

    def _slice(self, lid: int, L: Layer) -> None:
        """A channel slice is a view of its input (memory_plan.concat_views); nothing to run."""

    def end(self) -> None:
        self._emit(isa.make("END"))
