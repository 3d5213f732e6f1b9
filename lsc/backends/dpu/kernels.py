"""Integer-exact DPU compute kernels on HWC int8 tiles (the arithmetic docs/isa.md defines).

``requantize`` (int64) is the reference arithmetic of every activation; the fast paths are
checked against it (tests/backends/dpu/test_dpu_kernels.py, test_simulator_kernels.py).

Convolution (``conv``, ``deconv``) is one exact GEMM of the im2col columns that yields
``v = acc · 2^-s + base``, the requantization's shift ``s``, rounding half and offset already
applied. Engine "ort" (``Scratch.engine``, the default): ONNX Runtime's uint8 x uint8 integer
GEMM (exact in int32), with the scale and bias applied in one multiply-add whose result
bound decides float32 / float64 / int64. Engine "numpy": one float BLAS GEMM of the columns
plus a ones column, times the weights scaled by 2^(up - s) plus a bias row; every partial
sum, in whatever order and with or without FMA, is a multiple of 2^-s below 2^(24 - s) in
magnitude when ``128 · max_o Σ|w_o| · 2^up + |bias + offset| < 2^24`` (checked per
instruction from its weights): float32 then holds it exactly; otherwise float64 (the same
bound against 2^53), else int64. Scaling by a power of two is exact. ``Finish`` then ends the requantization in two or three passes: clip and
truncate (floor on non-negative values), and for the hard activations a table of the
reference arithmetic over the small range of ``t = R(acc, c - g)`` (DPU variants) or of acc
(exact variants) outside which the output saturates or is constant. Leaky and tables above
LUT_MAX take ``requantize_float`` / int64.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from lsc.backends.dpu.act import Act
from lsc.errors import LscInputError

HS_GUARD = 4            # guard bits the hard-swish/hard-sigmoid unit keeps


def round_shift(v: np.ndarray, s: int, rnd: int) -> np.ndarray:
    """``v · 2^-s`` rounded to an integer: rnd 0 = half toward +inf (DPU_ROUND), 1 = half to even.

    ``s <= 0`` is an exact left shift. ``v`` is int64.
    """
    if s <= 0:
        return v << (-s)
    if rnd == 0:
        return (v + (1 << (s - 1))) >> s
    q = v >> s
    r = v & ((1 << s) - 1)
    half = 1 << (s - 1)
    return q + ((r > half) | ((r == half) & ((q & 1) == 1)))


def div_round(num: np.ndarray, den: int, rnd: int) -> np.ndarray:
    """``num / den`` (den > 0) rounded: rnd 0 half toward +inf, 1 half to even. int64."""
    q = num // den
    r2 = 2 * (num - q * den)
    if rnd == 0:
        return q + (r2 >= den)
    return q + ((r2 > den) | ((r2 == den) & ((q & 1) == 1)))


def saturate8(v: np.ndarray) -> np.ndarray:
    return np.clip(v, -128, 127).astype(np.int8)


def requantize(acc: np.ndarray, shift_cut: int, act: int, act_pos: int, rnd: int) -> np.ndarray:
    """int64 accumulator at position P = shift_cut + act_pos → int8 at position act_pos.

    act: 0 none, 1 relu, 2 relu6, 3 leaky (26/256), 4 hard-swish, 5 hard-sigmoid (the DPU's
    2731/2^14 arithmetic), 6 / 7 hard-swish / hard-sigmoid with an exact division by 6 (one
    rounding of the exact rational value, the float reference's arithmetic).
    ReLU, ReLU6 and LeakyReLU apply exactly in the accumulator domain before the one
    rounding. Hard-swish/hard-sigmoid first round to the output position plus
    ``g = min(HS_GUARD, shift_cut)`` guard bits, t, then compute
    ``t · clip(t + 3·2^(o+g), 0, 6·2^(o+g)) · 2731 / 2^(14 + o + 2g)`` (hard-swish) or
    ``clip(t + 3·2^(o+g), 0, 6·2^(o+g)) · 2731 / 2^(14 + g)`` (hard-sigmoid), rounded.
    """
    if act == Act.NONE:
        y = round_shift(acc, shift_cut, rnd)
    elif act == Act.RELU:
        y = round_shift(np.maximum(acc, 0), shift_cut, rnd)
    elif act == Act.RELU6:
        p = shift_cut + act_pos
        y = round_shift(np.clip(acc, 0, 6 << p), shift_cut, rnd)
    elif act == Act.LEAKY:
        pos = round_shift(acc, shift_cut, rnd)
        neg = round_shift(acc * 26, shift_cut + 8, rnd)
        y = np.where(acc >= 0, pos, neg)
    elif act >= Act.HARDSWISH_EXACT:
        p = shift_cut + act_pos
        h = np.clip(acc + (3 << p), 0, 6 << p)
        if act == Act.HARDSIGMOID_EXACT:
            y = div_round(h, 6 << shift_cut, rnd)
        else:
            mid = np.abs(acc) < (3 << p)                      # elsewhere h is 0 or 6·2^p: no product
            prod = np.where(mid, acc, 0) * np.where(mid, h, 0)
            y = np.where(mid, div_round(prod, 6 << (2 * p - act_pos), rnd),
                         np.where(acc > 0, round_shift(acc, shift_cut, rnd), 0))
    else:
        g = min(HS_GUARD, shift_cut)
        o = act_pos
        t = round_shift(acc, shift_cut - g, rnd)
        h = np.clip(t + (3 << (o + g)), 0, 6 << (o + g))
        if act == Act.HARDSWISH:
            y = round_shift(t * h * 2731, 14 + o + 2 * g, rnd)
        else:
            y = round_shift(h * 2731, 14 + g, rnd)
    return saturate8(y)


def _pad(x: np.ndarray, pt: int, pb: int, pl: int, pr: int, value: int = 0) -> np.ndarray:
    if pt or pb or pl or pr:
        return np.pad(x, ((pt, pb), (pl, pr), (0, 0)), constant_values=value)
    return x


def _bias(acc: np.ndarray, bias: np.ndarray, shift_bias: int) -> np.ndarray:
    """``shift_bias >= 0``: acc + (bias << shift_bias); ``< 0``: (acc << -shift_bias) + bias
    (the bias is finer than the accumulator; the sum is at position P − shift_bias)."""
    b = bias.astype(np.int64)
    if shift_bias >= 0:
        return acc + (b << shift_bias)
    return (acc << (-shift_bias)) + b


def effective_cut(shift_cut: int, shift_bias: int) -> int:
    """The rounding shift after the bias: ``shift_cut − shift_bias`` when the bias is finer
    (``shift_bias < 0`` moves the sum to position P − shift_bias), else ``shift_cut``."""
    return shift_cut - min(shift_bias, 0)


def _fround_ratio(n: np.ndarray, den: float, rnd: int) -> np.ndarray:
    """round(n / den) for integer-valued float64 ``n`` with |n| < 2^52 and den = 6·2^j, exactly.

    z = n / den is the correctly rounded quotient, off by at most |z|·2^-53 < 1 / (12·2^j);
    the true quotient is either exactly a tie/integer or at least 1 / (6·2^j) away from every
    integer and half-integer, so floor, the tie test and rint on z are those of the exact
    value.
    """
    z = n / den
    if rnd == 1:
        return np.rint(z)
    f = np.floor(z)
    return f + ((z - f) >= 0.5)


def requantize_float(acc: np.ndarray, shift_cut: int, act: int, act_pos: int, rnd: int) -> np.ndarray:
    """``requantize`` on an exact integer-valued float accumulator (same results, fewer passes).

    Scaling by a power of two is exact in binary floating point; ``floor(v + 0.5)`` is exact
    because |v| < 2^23 (float32, shift_cut >= 1) and ``rint`` rounds half to even exactly.
    The exact hard activations compute in float64 while every intermediate product stays
    below 2^52 (checked from max |acc|), so it is exact; otherwise, and for leaky and the DPU's
    2731/2^14 hard activations (as fast in int64), they take the int64 path.
    """
    c, o = shift_cut, act_pos
    if act in (Act.HARDSWISH_EXACT, Act.HARDSIGMOID_EXACT):
        amax = float(np.abs(acc).max()) if acc.size else 0.0
        if amax * float(6 << (c + o)) < 2.0 ** 52:
            a64 = acc.astype(np.float64)
            p = c + o
            h = np.clip(a64 + float(3 << p), 0.0, float(6 << p))
            y = _fround_ratio(h, float(6 << c), rnd) if act == Act.HARDSIGMOID_EXACT else \
                _fround_ratio(a64 * h, float(6 << (p + c)), rnd)
            return np.clip(y, -128, 127).astype(np.int8)
    if act >= Act.LEAKY:
        return requantize(acc.astype(np.int64), c, act, o, rnd)
    if shift_cut <= 0 and acc.dtype == np.float32:
        return requantize(acc.astype(np.int64), shift_cut, act, act_pos, rnd)
    if act == Act.RELU:
        np.maximum(acc, 0, out=acc)
    elif act == Act.RELU6:
        np.clip(acc, 0, float(6 << (shift_cut + act_pos)), out=acc)
    acc *= acc.dtype.type(2.0 ** -shift_cut)
    if rnd == 0:
        acc += acc.dtype.type(0.5)
        np.floor(acc, out=acc)
    else:
        np.rint(acc, out=acc)
    np.clip(acc, -128, 127, out=acc)
    return acc.astype(np.int8)


GEMM_ENGINES = ("ort", "numpy")


class Scratch:
    """Reusable scratch memory for the kernels' temporaries (one per simulator, single
    threaded): large arrays are then not allocated, and page-faulted, per instruction.
    ``get`` returns a view that is valid until the next ``get`` of the same key. ``engine``
    picks the convolution GEMM (``GEMM_ENGINES``; both give identical results)."""

    def __init__(self, engine: str = "ort"):
        if engine not in GEMM_ENGINES:
            raise LscInputError(f"GEMM engine {engine!r} is not one of {GEMM_ENGINES}")
        self.engine = engine
        self._bufs: dict[str, np.ndarray] = {}

    def get(self, key: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        dt = np.dtype(dtype)
        n = math.prod(shape) * dt.itemsize
        buf = self._bufs.get(key)
        if buf is None or buf.size < n:
            buf = self._bufs[key] = np.empty(max(n, 64), np.uint8)
        return buf[:n].view(dt).reshape(shape)


class _Fresh:
    """``Scratch`` stand-in that allocates (kernels called without a scratch)."""

    engine = "ort"

    @staticmethod
    def get(key: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        return np.empty(shape, dtype)


LUT_MAX = 1 << 18       # activation tables above this many entries (256 KiB) take the general path


@dataclass(frozen=True)
class Finish:
    """How a fused requantization ends (``conv``, ``deconv``, ``elew``), on ``v = acc · 2^-s + base``
    computed exactly: ``rint`` (rnd 1; rnd 0 folds its +1/2 into the offset), clip to
    ``[lo, hi]`` and truncate, which is floor on these non-negative values; then either
    ``lut[v]`` (hard activations: ``t = R(acc, s)`` indexes a table of the reference
    arithmetic over every t that does not saturate) or ``v - 128`` (``base`` holds 128)."""

    s: int
    base: int
    lo: int
    hi: int
    rint: bool
    lut: np.ndarray | None = None

    def offset(self) -> int:
        """``base · 2^s`` plus the rnd-0 half, in accumulator units (an integer)."""
        half = 1 << (self.s - 1) if self.s >= 1 and not self.rint else 0
        return (self.base << self.s) + half


@functools.lru_cache(maxsize=64)
def finish_for(act: int, cut: int, act_pos: int, rnd: int) -> Finish | None:
    """The fused ending of ``requantize(acc, cut, act, act_pos, rnd)``, or None where the
    activation needs the general path (leaky, tables above LUT_MAX)."""
    if cut > 40 or cut + act_pos > 40:         # far outside what a layer uses: the general path
        return None
    if act in (Act.NONE, Act.RELU, Act.RELU6):
        lo = -128 if act == Act.NONE else 0
        hi = 127
        if act == Act.RELU6:       # R is monotone: R(clip(acc, 0, 6·2^p)) = clip(R(acc), R(0), R(6·2^p))
            hi = min(127, int(round_shift(np.array([6 << (cut + act_pos)], np.int64), cut, rnd)[0]))
        return Finish(cut, 128, lo + 128, hi + 128, rnd == 1 and cut >= 1)
    if act in (Act.HARDSWISH_EXACT, Act.HARDSIGMOID_EXACT):
        # the output is a function of acc itself: 0 (or constant) below -3·2^p, sat(R(acc, c))
        # above 3·2^p, so a table over [-3·2^p, max(3·2^p, 128·2^c)] covers every acc
        p = cut + act_pos
        lo, hi = -(3 << p), max(3 << p, 128 << cut)
        return _table(act, cut, act_pos, rnd, 0, lo, hi)
    if act not in (Act.HARDSWISH, Act.HARDSIGMOID):
        return None
    g = min(HS_GUARD, cut)
    s, o = cut - g, act_pos
    t_lo = -(3 << (o + g))                     # below: relu6(t + 3) = 0, so the output is 0
    t_hi = max(3 << (o + g), 128 << g)         # above: saturated (hard-swish) or constant (sigmoid)
    return _table(act, cut, act_pos, rnd, s, t_lo, t_hi)


def _table(act: int, cut: int, act_pos: int, rnd: int, s: int, t_lo: int, t_hi: int) -> Finish | None:
    """The Finish indexing a table of ``requantize`` over t = R(acc, s) in [t_lo, t_hi]
    (outside, the output equals the end entries); None when the table exceeds LUT_MAX."""
    n = t_hi - t_lo + 1
    if n > LUT_MAX:
        return None
    t = np.arange(t_lo, t_hi + 1, dtype=np.int64)
    lut = requantize(t << s, cut, act, act_pos, rnd)      # the reference arithmetic on every t
    lut.setflags(write=False)
    return Finish(s, -t_lo, 0, n - 1, rnd == 1 and s >= 1, lut)


def _abs_rows(w2: np.ndarray) -> int:
    """max over output channels of Σ|w| (int8 rows)."""
    return int(np.abs(w2.astype(np.int16)).sum(axis=1, dtype=np.int64).max()) if w2.size else 0


def _exact_dtype(wsum: int, b_al: np.ndarray, up: int, off: int):
    """float32 when every partial sum of ``Σ x·w · 2^up + b_al + off`` (|x| <= 128, ``wsum`` =
    max Σ|w|, or K · 128 for any weights) stays below 2^24 in magnitude, float64 below 2^53,
    else int64. In those ranges every partial sum, in any order, with or without FMA, is an
    integer the type holds exactly (scaled by a power of two, which changes no mantissa bit)."""
    bound = (128 * wsum << up) + (int(np.abs(b_al + off).max()) if b_al.size else abs(off))
    if bound < 1 << 24:
        return np.float32
    if bound < 1 << 53:
        return np.float64
    return np.int64


def _padded(x, pads, ws, key: str, dt) -> np.ndarray:
    """``x`` with its zero padding, as int8 or as offset-binary uint8 (x + 128; 0x80 is 0)."""
    pt, pb, pl, pr = pads
    u8 = dt == np.uint8
    if not any(pads) and not u8:
        return x
    ih, iw, ic = x.shape
    xp = ws.get(key, (ih + pt + pb, iw + pl + pr, ic), np.uint8 if u8 else np.int8)
    fill = 0x80 if u8 else 0
    xp[:pt] = fill
    xp[pt + ih:] = fill
    xp[pt:pt + ih, :pl] = fill
    xp[pt:pt + ih, pl + iw:] = fill
    if u8:
        np.bitwise_xor(x.view(np.uint8), np.uint8(0x80), out=xp[pt:pt + ih, pl:pl + iw])
    else:
        xp[pt:pt + ih, pl:pl + iw] = x
    return xp


def _im2col(x, kh, kw, sh, sw, pads, oh, ow, dt, ws, ones: bool) -> np.ndarray:
    """(OH·OW, KH·KW·IC [+ 1]) columns of ``x`` in ``dt`` (uint8: offset binary, x + 128);
    with ``ones`` a last column of 1 (it picks up the bias row of the weights)."""
    ic = x.shape[2]
    k = kh * kw * ic
    cols = ws.get("cols", (oh * ow, k + ones), dt)
    if ones:
        cols[:, k] = 1
    if kh == kw == sh == sw == 1 and not any(pads):
        if dt == np.uint8:
            np.bitwise_xor(x.view(np.uint8).reshape(oh * ow, ic), np.uint8(0x80), out=cols)
        else:
            np.copyto(cols[:, :k], x.reshape(oh * ow, ic), casting="unsafe")
        return cols
    xp = _padded(x, pads, ws, "pad", dt)
    r, c, e = xp.strides
    win = np.ndarray((oh, ow, kh, kw, ic), xp.dtype, xp, 0, (sh * r, sw * c, r, c, e))
    it, row = cols.itemsize, (k + ones) * cols.itemsize
    dst = np.ndarray((oh, ow, kh, kw, ic), cols.dtype, cols, 0, (ow * row, row, kw * ic * it, ic * it, it))
    np.copyto(dst, win, casting="unsafe")
    return cols


@functools.lru_cache(maxsize=2)
def _ort_gemm(to_float: bool):
    """An ONNX Runtime session for the exact integer GEMM of uint8 (P, K) x (K, N) with zero
    points 128: MatMulInteger → int32 Σ (a - 128)(b - 128), or com.microsoft
    MatMulIntegerToFloat → float32 that sum · scale + bias (the same int32 sum, then one
    multiply-add, exact where ``_exact_dtype`` says float32). uint8 x uint8 is the MLAS kernel
    that widens to 16 bits before multiplying (uint8 x int8 on AVX2 may saturate)."""
    from onnx import TensorProto, helper, numpy_helper

    from lsc.ir.ort import make_session

    zp = [numpy_helper.from_array(np.array(128, np.uint8), n) for n in ("za", "zb")]
    ins = [helper.make_tensor_value_info("a", TensorProto.UINT8, ["P", "K"]),
           helper.make_tensor_value_info("b", TensorProto.UINT8, ["K", "N"])]
    if to_float:
        ins += [helper.make_tensor_value_info("sa", TensorProto.FLOAT, []),
                helper.make_tensor_value_info("bias", TensorProto.FLOAT, ["N"])]
        one = numpy_helper.from_array(np.array(1, np.float32), "sb")
        node = helper.make_node("MatMulIntegerToFloat", ["a", "b", "sa", "sb", "za", "zb", "bias"], ["y"],
                                domain="com.microsoft")
        out, inits = TensorProto.FLOAT, zp + [one]
    else:
        node = helper.make_node("MatMulInteger", ["a", "b", "za", "zb"], ["y"])
        out, inits = TensorProto.INT32, zp
    g = helper.make_graph([node], "int_gemm", ins, [helper.make_tensor_value_info("y", out, ["P", "N"])], inits)
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13), helper.make_opsetid("com.microsoft", 1)])
    model.ir_version = 8
    sess = make_session(model, threads=1)
    names = [i.name for i in ins]
    return lambda *args: sess.run(["y"], dict(zip(names, args)))[0]


INT32_GEMM_K = 1 << 17     # K·2^14 < 2^31: the int32 GEMM's sum of K int8 products is exact


def _gemm(x, kh, kw, sh, sw, pads, oh, ow, w2: np.ndarray, b_al: np.ndarray, up: int, fin: Finish | None, ws):
    """``v = (Σ x·w · 2^up + b_al + offset) · 2^-s`` exactly, for every output pixel and
    column (w2: (N, K) int8, one row per output column; b_al: (N,) aligned bias); float32 /
    float64 where ``_exact_dtype`` allows, else int64 (then not scaled by 2^-s).

    Engine "ort": an int32 GEMM of offset-binary columns (exact: int32 holds K·2^14, and it
    wraps modulo 2^32 anyway), then one scale-and-add pass whose exactness needs only the
    final values' bound (K · 128 · 128 for any weights). Engine "numpy": one float GEMM with
    a ones column and a bias row, exact by the weights' own bound max Σ|w|."""
    s, off = (fin.s, fin.offset()) if fin is not None else (0, 0)
    n, k = w2.shape
    if ws.engine == "ort" and k < INT32_GEMM_K:
        dt = _exact_dtype(128 * k, b_al, up, off)
        if dt != np.float32:                              # the weights' own bound may allow float32
            dt = _exact_dtype(_abs_rows(w2), b_al, up, off)
        cols = _im2col(x, kh, kw, sh, sw, pads, oh, ow, np.uint8, ws, ones=False)
        wu = ws.get("wu8", (k, n), np.uint8)
        np.bitwise_xor(w2.view(np.uint8).T, np.uint8(0x80), out=wu)
        if dt == np.float32:
            bias_row = ((b_al + off).astype(np.float64) * 2.0 ** -s).astype(np.float32)
            return _ort_gemm(True)(cols, wu, np.array(2.0 ** (up - s), np.float32), bias_row)
        acc = _ort_gemm(False)(cols, wu)
        if dt == np.int64:
            return (acc.astype(np.int64) << up) + (b_al + off)
        v = acc.astype(np.float64) * 2.0 ** (up - s)
        v += (b_al + off).astype(np.float64) * 2.0 ** -s
        return v
    dt = _exact_dtype(_abs_rows(w2), b_al, up, off)
    if dt == np.int64:
        cols = _im2col(x, kh, kw, sh, sw, pads, oh, ow, np.int64, ws, ones=True)
        wm = np.concatenate([w2.astype(np.int64) << up, (b_al + off)[:, None]], axis=1)
        return cols @ wm.T
    wm = ws.get("wm", (n, k + 1), dt)
    np.multiply(w2, dt(2.0 ** (up - s)), out=wm[:, :k], casting="unsafe")
    wm[:, k] = (b_al + off).astype(np.float64) * 2.0 ** -s
    cols = _im2col(x, kh, kw, sh, sw, pads, oh, ow, dt, ws, ones=True)
    v = ws.get("acc", (cols.shape[0], n), dt)
    np.matmul(cols, wm.T, out=v)
    return v


def _finish(v: np.ndarray, fin: Finish, out: np.ndarray) -> None:
    """Apply ``fin`` to the exact float ``v`` (modified in place), writing int8 ``out``.
    Truncation is floor here: values below 0 only occur where the clip (or ``take``'s clip
    mode) maps them to index 0 either way."""
    if fin.rint:
        np.rint(v, out=v)
    if fin.lut is None:
        u = out.view(np.uint8)
        np.clip(v, fin.lo, fin.hi, out=u, casting="unsafe")
        np.bitwise_xor(u, np.uint8(0x80), out=u)
    else:
        np.take(fin.lut, v.astype(np.intp), out=out, mode="clip")


def _requant_into(v, fin, cut, act, act_pos, rnd, out2d) -> None:
    """Finish ``_gemm``'s result into int8 ``out2d``: fused, or the general requantization
    (on int64 ``v`` after removing the offset)."""
    if v.dtype == np.int64:
        out2d[...] = requantize(v - (fin.offset() if fin is not None else 0), cut, act, act_pos, rnd)
    elif fin is not None:
        _finish(v, fin, out2d)
    else:
        out2d[...] = requantize_float(v, cut, act, act_pos, rnd)


def _aligned_bias(bias: np.ndarray, shift_bias: int) -> tuple[np.ndarray, int]:
    """(bias at the accumulator's position, the left shift ``up`` of the products): the sum is
    ``acc · 2^up + b_al`` at position P + up (docs/isa.md, shift_bias)."""
    b = bias.astype(np.int64)
    if shift_bias >= 0:
        return b << shift_bias, 0
    return b, -shift_bias


class ConvPlan:
    """CONV bound to its operand arrays (views of the banks whose bytes it reads at every
    call): geometry, Finish and scratch views are worked out once, so an instruction costs
    its numpy passes and one GEMM call. The fast path (engine "ort", a fused Finish, float32
    exact) is the general path's float32 case with its views cached; anything else runs the
    general path (``_gemm``)."""

    def __init__(self, x, w, bias, kh, kw, sh, sw, pads, shift_bias, shift_cut, act, act_pos, rnd, ws=None):
        self.ws = ws or _Fresh
        ih, iw, ic = x.shape
        oc = w.shape[0]
        oh = (ih + pads[0] + pads[1] - kh) // sh + 1
        ow = (iw + pads[2] + pads[3] - kw) // sw + 1
        self.x, self.w2, self.bias, self.shape = x, w.reshape(oc, kh * kw * ic), bias, (oh, ow, oc)
        self.geom = (kh, kw, sh, sw, tuple(pads), oh, ow)
        self.sb, self.up, self.req = shift_bias, max(0, -shift_bias), (act, act_pos, rnd)
        self.cut = effective_cut(shift_cut, shift_bias)
        self.fin = finish_for(act, self.cut, act_pos, rnd)
        k = self.w2.shape[1]
        self.fast = self.ws.engine == "ort" and k < INT32_GEMM_K and self.fin is not None
        if self.fast:
            self.scale = np.array(2.0 ** (self.up - self.fin.s), np.float32)
            self.static = (128 * 128 * k) << self.up         # |Σ x·w| · 2^up for any weights
        self._views = None
        self._wsrc = None          # the weights ``wu`` was made from (a plan owns its ``wu``)

    def _make_views(self):
        kh, kw, sh, sw, (pt, pb, pl, pr), oh, ow = self.geom
        ih, iw, ic = self.x.shape
        n, k = self.w2.shape
        cols = self.ws.get("cols", (oh * ow, k), np.uint8)
        xu = self.x.view(np.uint8)
        if kh == kw == sh == sw == 1 and not (pt or pb or pl or pr):
            return cols, (), (xu.reshape(oh * ow, ic), cols), None, np.empty((k, n), np.uint8)
        xp = self.ws.get("pad", (ih + pt + pb, iw + pl + pr, ic), np.uint8)
        borders = tuple(b for b in (xp[:pt], xp[pt + ih:], xp[pt:pt + ih, :pl], xp[pt:pt + ih, pl + iw:]) if b.size)
        r, c, e = xp.strides
        win = np.ndarray((oh, ow, kh, kw, ic), np.uint8, xp, 0, (sh * r, sw * c, r, c, e))
        dst = np.ndarray((oh, ow, kh, kw, ic), np.uint8, cols, 0, (ow * k, k, kw * ic, ic, 1))
        return cols, borders, (xu, xp[pt:pt + ih, pl:pl + iw]), (win, dst), np.empty((k, n), np.uint8)

    def __call__(self, out=None) -> np.ndarray:
        y = np.empty(self.shape, np.int8) if out is None else out
        out2d = y.reshape(-1, self.shape[2])
        if self.fast and self._fast(out2d):
            return y
        kh, kw, sh, sw, pads, oh, ow = self.geom
        b_al, up = _aligned_bias(self.bias, self.sb)
        v = _gemm(self.x, kh, kw, sh, sw, pads, oh, ow, self.w2, b_al, up, self.fin, self.ws)
        _requant_into(v, self.fin, self.cut, *self.req, out2d)
        return y

    def _fast(self, out2d) -> bool:
        """The float32 case of ``_gemm`` (engine "ort"); False (nothing written) where the
        exactness bound needs float64 or int64."""
        fin = self.fin
        b_al = self.bias.astype(np.int64)
        if self.sb > 0:
            b_al <<= self.sb
        b_al += fin.offset()
        bmax = int(np.abs(b_al).max())
        if self._views is None:
            self._views = self._make_views()
        cols, borders, (src, inner), copy, wu = self._views
        if self._wsrc is None or not np.array_equal(self._wsrc, self.w2):     # the bank's weights changed
            self._wsrc = self.w2.copy()
            np.bitwise_xor(self._wsrc.view(np.uint8).T, np.uint8(0x80), out=wu)
            self._wbound = min(self.static, 128 * _abs_rows(self._wsrc) << self.up)
        if self._wbound + bmax >= 1 << 24:
            return False
        for b in borders:
            b.fill(0x80)
        np.bitwise_xor(src, np.uint8(0x80), out=inner)
        if copy is not None:
            np.copyto(copy[1], copy[0])
        bias_row = (b_al.astype(np.float64) * 2.0 ** -fin.s).astype(np.float32)
        _finish(_ort_gemm(True)(cols, wu, self.scale, bias_row), fin, out2d)
        return True


def conv(x, w, bias, kh, kw, sh, sw, pads, shift_bias, shift_cut, act, act_pos, rnd, out=None, ws=None):
    """x (H, W, IC) int8, w (OC, KH, KW, IC) int8, bias (OC,) int32 → (OH, OW, OC) int8
    (``out``: write there; ``ws``: a Scratch)."""
    return ConvPlan(x, w, bias, kh, kw, sh, sw, pads, shift_bias, shift_cut, act, act_pos, rnd, ws)(out)


def dwconv(x, w, bias, kh, kw, sh, sw, pads, shift_bias, shift_cut, act, act_pos, rnd, out=None):
    """Depthwise: x (H, W, C), w (C, KH, KW), bias (C,) → (OH, OW, C) int8."""
    xp = _pad(x, *pads).astype(np.int32)
    oh = (xp.shape[0] - kh) // sh + 1
    ow = (xp.shape[1] - kw) // sw + 1
    acc = np.zeros((oh, ow, x.shape[2]), dtype=np.int32)
    wi = w.astype(np.int32)
    for a in range(kh):
        for b in range(kw):
            acc += xp[a:a + sh * (oh - 1) + 1:sh, b:b + sw * (ow - 1) + 1:sw] * wi[:, a, b]
    acc = _bias(acc.astype(np.int64), bias, shift_bias)
    return _emit(requantize(acc, effective_cut(shift_cut, shift_bias), act, act_pos, rnd), out)


def deconv(x, w, bias, k_h, k_w, shift_bias, shift_cut, act, act_pos, rnd, out=None, ws=None):
    """Transposed conv with kernel == stride, no padding: w (OC, KH, KW, IC); one GEMM as in
    ``conv`` with (KH, KW, OC) output columns."""
    ws = ws or _Fresh
    h, wd, ic = x.shape
    oc = w.shape[0]
    cut = effective_cut(shift_cut, shift_bias)
    fin = finish_for(act, cut, act_pos, rnd)
    b_al, up = _aligned_bias(np.tile(bias, k_h * k_w), shift_bias)
    w2 = np.ascontiguousarray(w.transpose(1, 2, 0, 3)).reshape(k_h * k_w * oc, ic)
    v = _gemm(x, 1, 1, 1, 1, (0, 0, 0, 0), h, wd, w2, b_al, up, fin, ws)
    y = ws.get("deconv_out", (h * wd, k_h * k_w * oc), np.int8)
    _requant_into(v, fin, cut, act, act_pos, rnd, y)
    res = np.empty((h * k_h, wd * k_w, oc), np.int8) if out is None else out
    res.reshape(h, k_h, wd, k_w, oc)[...] = y.reshape(h, wd, k_h, k_w, oc).transpose(0, 2, 1, 3, 4)
    return res


def pool(x, mode, kh, kw, sh, sw, pads, mult, shift, rnd, out=None):
    """Max pooling (pads read as -128) or average: round(Σ · mult · 2^-shift)."""
    xp = _pad(x, *pads, value=-128 if mode == 0 else 0)
    oh = (xp.shape[0] - kh) // sh + 1
    ow = (xp.shape[1] - kw) // sw + 1
    if mode == 0:                          # separable: the window max is the max of row maxima
        r = xp[:, :sw * (ow - 1) + 1:sw].copy()
        for b in range(1, kw):
            np.maximum(r, xp[:, b:b + sw * (ow - 1) + 1:sw], out=r)
        m = r[:sh * (oh - 1) + 1:sh].copy()
        for a in range(1, kh):
            np.maximum(m, r[a:a + sh * (oh - 1) + 1:sh], out=m)
        return _emit(m, out)
    if kh == xp.shape[0] and kw == xp.shape[1]:
        acc = xp.astype(np.int64).sum(axis=(0, 1), keepdims=True)
    else:
        acc = np.zeros((oh, ow, x.shape[2]), dtype=np.int64)
        for a in range(kh):
            for b in range(kw):
                acc += xp[a:a + sh * (oh - 1) + 1:sh, b:b + sw * (ow - 1) + 1:sw]
    return _emit(saturate8(round_shift(acc * mult, shift, rnd)), out)


def elew(a, b, kind, shift_a, shift_b, shift_out, act, rnd, bcast_c=0, out=None):
    """add: round(((a << sa) + (b << sb)) · 2^-so); mul: round(a · b · 2^-so); optional ReLU.

    Fused in float32 (``v = term · 2^-so + offset``, then ``Finish``) where ``so >= 0`` and
    every value stays below 2^24; else int64."""
    fin = finish_for(act, shift_out, 0, rnd) if shift_out >= 0 else None
    big = (128 << shift_a) + (128 << shift_b) if kind == 0 else 1 << 14
    if fin is not None and big + fin.offset() < 1 << 24:
        a2 = a.reshape(-1, bcast_c) if bcast_c else a
        f = np.float32
        if kind == 0:
            v = np.multiply(a2, f(2.0 ** (shift_a - shift_out)), dtype=f)
            v += np.multiply(b, f(2.0 ** (shift_b - shift_out)), dtype=f)
        else:
            v = np.multiply(a2, b, dtype=f)
            v *= f(2.0 ** -shift_out)
        v += f(fin.offset() * 2.0 ** -fin.s)
        y = np.empty(a.shape, np.int8) if out is None else out
        _finish(v.reshape(-1), fin, y)
        return y
    a64 = a.astype(np.int64)
    b64 = b.astype(np.int64)
    if bcast_c:
        a64 = a64.reshape(-1, bcast_c)
    acc = (a64 << shift_a) + (b64 << shift_b) if kind == 0 else a64 * b64
    if act == Act.RELU:
        acc = np.maximum(acc, 0)
    return _emit(saturate8(round_shift(acc, shift_out, rnd)).reshape(-1), out)


def act(a, shift_in, shift_cut, act_code, act_pos, rnd, out=None):
    """Standalone activation (ACT): the CONV activation table on ``a << shift_in`` (int8 → int8)."""
    return _emit(requantize(a.astype(np.int64) << shift_in, shift_cut, act_code, act_pos, rnd).reshape(-1), out)


def upsample(x, fh, fw, out=None):
    return _emit(np.repeat(np.repeat(x, fh, axis=0), fw, axis=1), out)


def _emit(y, out):
    if out is None:
        return y
    out[...] = y
    return out


def quantize_entry(x, pos, out):
    """Host side: float CHW ``x`` → int8 like ONNX QuantizeLinear (x · 2^pos, half to even, saturate) into HWC ``out``."""
    q = np.clip(np.rint(x * np.float32(2.0 ** pos)), -128, 127).astype(np.int8)
    out[...] = q.transpose(1, 2, 0)


def dequantize_exit(v, pos):
    """Host side: int8 → float32 ``v · 2^-pos`` (exact), in one pass."""
    return np.multiply(v, np.float32(2.0 ** -pos), dtype=np.float32)
