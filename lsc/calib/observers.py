"""Streaming observers: each sees one tensor of one image at a time, state is fixed-size.

``AbsHistogram`` keeps a histogram of |x| over [0, 2^e) with B bins. When a value ≥ 2^e
arrives the range doubles by summing adjacent bin pairs; since a value v always lands in
bin floor(v·B·2^-e) and floor(floor(a)/2) = floor(a/2), the counts are exactly those a
single-shot histogram over the final range would give: the state does not depend on the
order in which images arrive. ``ChannelMean`` accumulates per-channel means in exact
fixed-point integers (2^-40 resolution), for the same reason. Memory per observer:
B int64 counts, or C Python ints; nothing grows with the number of images.
"""

from __future__ import annotations

import math

import numpy as np

MEAN_FRAC_BITS = 40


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
        is a writable C-contiguous float32 array (one full-size copy fewer); the caller
        must not read ``x`` afterwards."""
        a = np.asarray(x, dtype=np.float32)
        if overwrite and a is x and a.flags.c_contiguous and a.flags.writeable:
            a = a.reshape(-1)
            np.abs(a, out=a)
        else:
            a = np.abs(a.ravel())
        if a.size == 0:
            return
        self.count += a.size
        m = float(a.max())
        self.amax = max(self.amax, m)
        if m == 0.0 and self.exp is None:
            self.zeros += a.size
            return
        if m > 0.0:
            need = math.frexp(m)[1]      # m < 2^need
            if self.exp is None or need > self.exp:
                self._grow_to(need)
        a *= np.float32(self.bins * 2.0 ** -self.exp)     # exact: a power of two
        idx = a.astype(np.intp)                            # floor; < bins since a < 2^exp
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


def spatial_variance_terms(tensors: list[np.ndarray]) -> np.ndarray:
    """For each layer tensor A (N, C, H, W): mean over N and C of Var_{H,W}(A) (population).

    Per-map variances in float32 (numpy's pairwise sums: ~1e-7 relative), averaged in
    float64."""
    return np.array([float(np.var(a, axis=(2, 3)).mean(dtype=np.float64)) for a in tensors])
