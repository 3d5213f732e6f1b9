"""Streaming observers: each sees one tensor of one image at a time, state is fixed-size.

``AbsHistogram`` keeps a histogram of |x| over [0, 2^e) with B bins. When a value ≥ 2^e
arrives the range doubles by summing adjacent bin pairs; since a value v always lands in
bin floor(v·B·2^-e) and floor(floor(a)/2) = floor(a/2), the counts are exactly those a
single-shot histogram over the final range would give: the state does not depend on the
order in which images arrive, nor on how a tensor is cut into pieces. ``update`` uses the
latter: it bins a tensor in blocks of ``HIST_BLOCK`` values that stay in the CPU cache
(abs, max, scale, int32 cast and bincount on one block at a time, scratch reused), which
is exactly the single-shot histogram and needs no tensor-sized temporaries. ``ChannelMean``
accumulates per-channel means in exact fixed-point integers (2^-40 resolution), for the
same reason. Memory per observer: B int64 counts, or C Python ints; nothing grows with the
number of images.
"""

from __future__ import annotations

import math

import numpy as np

MEAN_FRAC_BITS = 40
HIST_BLOCK = 1 << 16        # values per histogram block: 256 KiB of float32 + 256 KiB of int32
VAR_BLOCK = 1 << 16         # values per block of whole maps in ``spatial_variance_terms``


class AbsHistogram:
    """Histogram of |x| on [0, 2^exp) with ``bins`` equal bins (bins a power of two)."""

    def __init__(self, bins: int = 2048):
        if bins & (bins - 1):
            raise ValueError("bins must be a power of two")
        self.bins = bins
        self.exp: int | None = None
        self.counts = np.zeros(bins, dtype=np.int64)
        self.zeros = 0          # exact zeros seen before any range existed
        self.amax = 0.0
        self.count = 0

    def _grow_to(self, exp: int) -> None:
        if self.exp is None:
            self.exp = exp
            self.counts[0] += self.zeros
            self.zeros = 0
            return
        while self.exp < exp:
            c = self.counts
            self.counts = np.zeros_like(c)
            self.counts[: self.bins // 2] = c[0::2] + c[1::2]
            self.exp += 1

    def update(self, x: np.ndarray, overwrite: bool = False) -> None:
        """Add the values of ``x``. ``overwrite=True`` lets it take |x| in place when ``x``
        is a writable C-contiguous float32 array (no scratch copy of the block); the caller
        must not read ``x`` afterwards."""
        a = np.asarray(x, dtype=np.float32)
        in_place = overwrite and a is x and a.flags.c_contiguous and a.flags.writeable
        flat = a.reshape(-1)
        n = flat.size
        if n == 0:
            return
        blk = min(HIST_BLOCK, n)
        scratch = None if in_place else np.empty(blk, dtype=np.float32)
        idx = np.empty(blk, dtype=np.int32)      # bins ≤ 2^31: the bin index fits
        for s in range(0, n, blk):
            c = flat[s:s + blk]
            b = c if in_place else scratch[: c.size]
            np.abs(c, out=b)
            self._add_abs(b, idx[: c.size])

    def _add_abs(self, b: np.ndarray, idx: np.ndarray) -> None:
        """Add the |x| block ``b`` (float32, overwritten) using ``idx`` as int32 scratch."""
        self.count += b.size
        m = float(b.max())
        self.amax = max(self.amax, m)
        if m == 0.0 and self.exp is None:
            self.zeros += b.size
            return
        if m > 0.0:
            need = math.frexp(m)[1]      # m < 2^need
            if self.exp is None or need > self.exp:
                self._grow_to(need)
        b *= np.float32(self.bins * 2.0 ** -self.exp)     # exact: a power of two
        np.copyto(idx, b, casting="unsafe")                # floor; < bins since b < 2^exp
        self.counts += np.bincount(idx, minlength=self.bins)

    def merged(self, other: "AbsHistogram") -> "AbsHistogram":
        """A new histogram over both inputs (range = the larger one)."""
        out = AbsHistogram(self.bins)
        out.amax = max(self.amax, other.amax)
        out.count = self.count + other.count
        exps = [h.exp for h in (self, other) if h.exp is not None]
        out.zeros = self.zeros + other.zeros
        if exps:
            out._grow_to(max(exps))
            for h in (self, other):
                if h.exp is None:
                    continue
                c = h.counts
                for _ in range(out.exp - h.exp):
                    n = np.zeros_like(c)
                    n[: self.bins // 2] = c[0::2] + c[1::2]
                    c = n
                out.counts += c
                out.counts[0] += h.zeros
        return out

    def support(self, sub: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """(points, weights): each bin's count spread evenly over ``sub`` points inside it."""
        if self.exp is None:
            return np.zeros(1), np.array([float(self.zeros)])
        w = 2.0 ** self.exp / self.bins
        nz = np.nonzero(self.counts)[0]
        offs = (np.arange(sub) + 0.5) / sub
        pts = ((nz[:, None] + offs[None, :]) * w).ravel()
        wts = np.repeat(self.counts[nz].astype(np.float64) / sub, sub)
        return pts, wts


class ChannelMean:
    """Per-channel mean over N, H, W (axis 1 = channels), averaged over images, exactly."""

    def __init__(self):
        self.sums = None
        self.images = 0

    def update(self, y: np.ndarray) -> None:
        axes = tuple(i for i in range(y.ndim) if i != 1)
        m = y.mean(axis=axes, dtype=np.float64) if y.ndim > 1 else y.astype(np.float64)
        fixed = np.round(np.clip(m, -2.0 ** 22, 2.0 ** 22) * 2.0 ** MEAN_FRAC_BITS)
        ints = fixed.astype(np.int64).astype(object)
        self.sums = ints if self.sums is None else self.sums + ints
        self.images += 1

    def mean(self) -> np.ndarray:
        if self.sums is None:
            raise ValueError("no data observed")
        return np.array([float(s) / self.images / 2.0 ** MEAN_FRAC_BITS for s in self.sums])


class ErrorMeter:
    """Mean relative L2 error ‖y_q − y_ref‖ / ‖y_ref‖ over images and outputs, exactly summed."""

    def __init__(self):
        self.total = 0
        self.n = 0

    def update(self, ref: np.ndarray, got: np.ndarray) -> None:
        ref = ref.astype(np.float64)
        err = float(np.linalg.norm(got.astype(np.float64) - ref) / max(np.linalg.norm(ref), 1e-12))
        self.total += int(round(err * 2.0 ** MEAN_FRAC_BITS))
        self.n += 1

    def value(self) -> float:
        return float(self.total) / max(self.n, 1) / 2.0 ** MEAN_FRAC_BITS


def map_variances(a: np.ndarray) -> np.ndarray:
    """``np.var(a, axis=(2, 3))`` for a C-contiguous (N, C, H, W) array, computed on blocks
    of whole maps (≤ ``VAR_BLOCK`` values when a map is smaller) so that numpy's mean,
    difference and square stay in cache. Each map's variance is numpy's own reduction over
    that map's H·W contiguous values, so the result is bit-identical to the one-call form
    (tests/calib/test_observers.py)."""
    if a.ndim != 4 or not a.flags.c_contiguous:
        return np.var(a, axis=(2, 3))
    n, c, h, w = a.shape
    step = max(1, VAR_BLOCK // max(h * w, 1))
    if step >= c:
        return np.var(a, axis=(2, 3))
    parts = [np.var(a[i, c0:c0 + step], axis=(1, 2)) for i in range(n) for c0 in range(0, c, step)]
    return np.concatenate(parts).reshape(n, c)


def spatial_variance_terms(tensors: list[np.ndarray]) -> np.ndarray:
    """For each layer tensor A (N, C, H, W): mean over N and C of Var_{H,W}(A) (population).

    Per-map variances in float32 (numpy's pairwise sums: ~1e-7 relative, ``map_variances``),
    averaged in float64."""
    return np.array([float(map_variances(a).mean(dtype=np.float64)) for a in tensors])
