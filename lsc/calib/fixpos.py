"""Power-of-two fix positions: real = int · 2^-pos, int8 symmetric in [-128, 127].

NonOverflow: the finest position whose range still holds the observed |x| maximum,
pos = floor(log2(127 / amax)). MinMSE: that position and the next ``MINMSE_EXTRA`` finer
ones (pos+1 … pos+3, which clip the largest values but round the rest more finely); the
one with the lowest squared error over the observed distribution wins (ties → the
coarser, non-clipping one). For activations the distribution is the streaming |x|
histogram (each bin's count spread over 8 points inside it); for weights the values
themselves. A tensor that was all zeros gets ``DEFAULT_POS``.

Rounding: weights and biases use STD_ROUND (half away from zero) like the DPU toolchain;
activation quantization in the QDQ graph is ONNX QuantizeLinear (half to even).
"""

from __future__ import annotations

import math

import numpy as np

from lsc.calib.observers import AbsHistogram

QMIN, QMAX = -128, 127
MINMSE_EXTRA = 3
DEFAULT_POS = 7
METHODS = ("minmse", "nonoverflow")


def std_round(x: np.ndarray) -> np.ndarray:
    """Round half away from zero."""
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def nonoverflow_pos(amax: float) -> int:
    if amax <= 0 or not math.isfinite(amax):
        return DEFAULT_POS
    pos = math.floor(math.log2(QMAX / amax))
    while QMAX * 2.0 ** -pos < amax:       # guard against log2 rounding
        pos -= 1
    while QMAX * 2.0 ** -(pos + 1) >= amax:
        pos += 1
    return pos


def _sq_error(points: np.ndarray, weights: np.ndarray | None, pos: int) -> float:
    """Squared error of quantizing the non-negative ``points`` at ``pos`` (STD_ROUND is
    floor(x + 0.5) for x ≥ 0; the positive side saturates at 127). Summed with numpy's
    pairwise float64 reduction, not BLAS (``np.dot``), whose result and speed depend on
    its thread count."""
    q = points * np.float32(2.0 ** pos)
    np.floor(q + np.float32(0.5), out=q)
    np.minimum(q, np.float32(QMAX), out=q)
    q *= np.float32(2.0 ** -pos)
    q -= points
    q *= q
    return float(q.sum(dtype=np.float64) if weights is None else (weights * q).sum())


def _pick(points, weights, amax, method) -> int:
    p0 = nonoverflow_pos(amax)
    if method == "nonoverflow" or amax <= 0:
        return p0
    if method != "minmse":
        raise ValueError(f"unknown fix-position method {method!r}")
    best, best_err = p0, _sq_error(points, weights, p0)
    for p in range(p0 + 1, p0 + 1 + MINMSE_EXTRA):
        e = _sq_error(points, weights, p)
        if e < best_err:
            best, best_err = p, e
    return best


def activation_pos(hist: AbsHistogram, method: str = "minmse") -> int:
    pts, wts = hist.support()
    return _pick(pts.astype(np.float32), wts, hist.amax, method)


def weight_pos(w: np.ndarray, method: str = "minmse") -> int:
    a = np.abs(w.astype(np.float32)).ravel()
    return _pick(a, None, float(a.max()) if a.size else 0.0, method)


def quantize_weight(w: np.ndarray, pos: int) -> np.ndarray:
    return np.clip(std_round(w.astype(np.float64) * 2.0 ** pos), QMIN, QMAX).astype(np.int8)


def quantize_bias(b: np.ndarray, pos: int) -> tuple[np.ndarray, int]:
    """int32 bias at ``pos``; returns (ints, number of saturated entries)."""
    v = std_round(b.astype(np.float64) * 2.0 ** pos)
    lo, hi = -2.0 ** 31, 2.0 ** 31 - 1
    sat = int(np.count_nonzero((v < lo) | (v > hi)))
    return np.clip(v, lo, hi).astype(np.int32), sat


# DPU shift limits (Quark refine step, dpu-target.md)
SHIFT_CUT_RANGE = (0, 16)
ELTWISE_READ_RANGE = (0, 7)


def conv_weight_pos_for_shift(wpos: int, ipos: int, opos: int) -> int:
    """Adjust a conv's weight position so shift_cut = wpos + ipos − opos lies in [0, 16]."""
    cut = wpos + ipos - opos
    if cut < SHIFT_CUT_RANGE[0]:
        return wpos + (SHIFT_CUT_RANGE[0] - cut)
    if cut > SHIFT_CUT_RANGE[1]:
        return wpos - (cut - SHIFT_CUT_RANGE[1])
    return wpos


class UnionFind:
    """Groups of tensors that must share one position (concat, pass-through ops)."""

    def __init__(self):
        self.parent: dict[str, str] = {}

    def find(self, x: str) -> str:
        self.parent.setdefault(x, x)
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, a: str, b: str) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            lo, hi = sorted((ra, rb))
            self.parent[hi] = lo

    def groups(self, names) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for n in sorted(names):
            out.setdefault(self.find(n), []).append(n)
        return out
