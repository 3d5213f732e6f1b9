"""The blocked observers compute exactly what the one-shot formulations did."""

import math

import numpy as np
import pytest

from lsc.calib import observers
from lsc.calib.observers import AbsHistogram, map_variances, spatial_variance_terms


class OneShotHistogram(AbsHistogram):
    """The previous ``AbsHistogram.update``, verbatim: the whole tensor in one pass."""

    def update(self, x, overwrite=False):
        a = np.abs(np.asarray(x, dtype=np.float32).ravel())
        if a.size == 0:
            return
        self.count += a.size
        m = float(a.max())
        self.amax = max(self.amax, m)
        if m == 0.0 and self.exp is None:
            self.zeros += a.size
            return
        if m > 0.0:
            need = math.frexp(m)[1]
            if self.exp is None or need > self.exp:
                self._grow_to(need)
        a *= np.float32(self.bins * 2.0 ** -self.exp)
        self.counts += np.bincount(a.astype(np.intp), minlength=self.bins)


def _state(h):
    return h.exp, h.amax, h.count, h.zeros, h.counts.tolist()


def _adversarial(rng, n):
    """Values on and next to bin edges and powers of two, signed zeros, denormals, and
    a wide dynamic range, shuffled."""
    edges = np.ldexp(1.0, np.arange(-30, 12)).astype(np.float32)
    near = np.concatenate([edges, np.nextafter(edges, np.float32(0)),
                           np.nextafter(edges, np.float32(np.inf))])
    grid = (np.arange(4096, dtype=np.float32) / 256).astype(np.float32)
    special = np.array([0.0, -0.0, 1e-45, -1e-45, 1.1754944e-38, 3.4e38 / 2**100], np.float32)
    body = (rng.standard_normal(n) * np.exp(rng.uniform(-8, 8, n))).astype(np.float32)
    x = np.concatenate([near, -near, grid, -grid, special, body])
    rng.shuffle(x)
    return x[: x.size // 16 * 16]


@pytest.mark.parametrize("block", [7, 4096, 1 << 16])
@pytest.mark.parametrize("bins", [64, 2048])
def test_blocked_histogram_equals_one_shot_bit_exactly(monkeypatch, block, bins):
    monkeypatch.setattr(observers, "HIST_BLOCK", block)
    rng = np.random.default_rng(7)
    images = [_adversarial(rng, 20000).reshape(1, -1, 4, 4) for _ in range(3)]
    images.insert(1, np.zeros((1, 3, 8, 8), np.float32))           # zeros after a range
    images.insert(0, np.zeros((1, 2, 5, 5), np.float32))           # zeros before any range
    images.append((rng.standard_normal((1, 4, 9, 9)) * 1e4).astype(np.float32))   # range grows
    new, old = AbsHistogram(bins), OneShotHistogram(bins)
    for x in images:
        new.update(x.copy(), overwrite=True)
        old.update(x)
    assert _state(new) == _state(old)
    # and the copying path (float64, strided, Fortran-ordered inputs) agrees too
    again = AbsHistogram(bins)
    for x in images:
        for view in (x.astype(np.float64), np.asfortranarray(x)):
            again.update(view)
    twice = OneShotHistogram(bins)
    for x in images:
        twice.update(x)
        twice.update(x)
    assert _state(again) == _state(twice)


def test_blocked_histogram_leading_zero_blocks_then_values(monkeypatch):
    monkeypatch.setattr(observers, "HIST_BLOCK", 16)
    x = np.zeros(100, np.float32)
    x[70:] = np.linspace(0.01, 3.0, 30, dtype=np.float32)
    new, old = AbsHistogram(64), OneShotHistogram(64)
    new.update(x)
    old.update(x)
    assert _state(new) == _state(old) and new.counts[0] >= 70


@pytest.mark.parametrize("shape", [(1, 3, 64, 64), (1, 48, 20, 20), (2, 7, 33, 17),
                                   (1, 600, 2, 2), (1, 5, 1, 1), (3, 100, 7, 9), (1, 2, 300, 301)])
def test_map_variances_bit_identical_to_numpy(monkeypatch, shape):
    monkeypatch.setattr(observers, "VAR_BLOCK", 1000)     # force several blocks
    rng = np.random.default_rng(sum(shape))
    for scale in (1e-3, 1.0, 300.0):
        a = (rng.standard_normal(shape) * scale
             + rng.standard_normal((1, shape[1], 1, 1)) * 3 * scale).astype(np.float32)
        want = np.var(a, axis=(2, 3))
        got = map_variances(a)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert np.array_equal(got, want)
        ref = np.array([float(np.var(a, axis=(2, 3)).mean(dtype=np.float64))])
        assert np.array_equal(spatial_variance_terms([a]), ref)


def test_map_variances_non_contiguous_falls_back_to_numpy():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((1, 8, 16, 16)).astype(np.float32)[:, ::2]
    assert np.array_equal(map_variances(a), np.var(a, axis=(2, 3)))
