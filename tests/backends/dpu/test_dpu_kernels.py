"""Kernels against straightforward int64 / exact-rational references (no ORT involved)."""

from __future__ import annotations

from fractions import Fraction
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lsc.backends.dpu import kernels as K


def _ref_round(v: int, s: int, rnd: int) -> int:
    x = Fraction(v, 2 ** s) if s >= 0 else Fraction(v * 2 ** -s)
    f = math.floor(x)
    if x - f == Fraction(1, 2):
        return f + 1 if rnd == 0 else (f if f % 2 == 0 else f + 1)
    return round(x)


@settings(max_examples=300, deadline=None)
@given(v=st.integers(-2 ** 40, 2 ** 40), s=st.integers(-4, 30), rnd=st.sampled_from([0, 1]))
def test_round_shift_matches_exact_rational(v, s, rnd):
    assert int(K.round_shift(np.array([v], np.int64), s, rnd)[0]) == _ref_round(v, s, rnd)


def test_dpu_round_is_half_up_and_even_is_half_even():
    v = np.array([-3, -2, -1, 1, 2, 3, 5], np.int64)          # /2: -1.5 -1 -0.5 0.5 1 1.5 2.5
    assert K.round_shift(v, 1, 0).tolist() == [-1, -1, 0, 1, 1, 2, 3]
    assert K.round_shift(v, 1, 1).tolist() == [-2, -1, 0, 0, 1, 2, 2]


def _naive_acc(x, w, bias, sh, sw, pads):
    pt, pb, pl, pr = pads
    xp = np.pad(x.astype(np.int64), ((pt, pb), (pl, pr), (0, 0)))
    oc, kh, kw, _ = w.shape
    oh, ow = (xp.shape[0] - kh) // sh + 1, (xp.shape[1] - kw) // sw + 1
    acc = np.zeros((oh, ow, oc), np.int64)
    for a in range(kh):
        for b in range(kw):
            patch = xp[a:a + sh * (oh - 1) + 1:sh, b:b + sw * (ow - 1) + 1:sw]
            acc += patch @ w[:, a, b, :].astype(np.int64).T
    return acc + bias.astype(np.int64)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10 ** 6), k=st.sampled_from([1, 3, 5]), s=st.sampled_from([1, 2]),
       ic=st.sampled_from([3, 40, 130]), act=st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7]),
       rnd=st.sampled_from([0, 1]))
def test_conv_equals_int64_reference(seed, k, s, ic, act, rnd):
    rng = np.random.default_rng(seed)
    x = rng.integers(-128, 128, (7, 6, ic)).astype(np.int8)
    w = rng.integers(-128, 128, (5, k, k, ic)).astype(np.int8)
    b = rng.integers(-2 ** 20, 2 ** 20, 5).astype(np.int32)
    p = k // 2
    pads = (p, p, p, p)
    cut, pos = 12, 4
    got = K.conv(x, w, b, k, k, s, s, pads, 0, cut, act, pos, rnd)
    want = K.requantize(_naive_acc(x, w, b, s, s, pads), cut, act, pos, rnd)
    np.testing.assert_array_equal(got, want)


def test_exact_hardswish_is_one_rounding_of_the_rational():
    cut, o = 6, 4
    p = cut + o
    acc = np.arange(-4 << p, 4 << p, 37, dtype=np.int64)
    got = K.requantize(acc, cut, 6, o, 1)
    for act in (6, 7):
        for rnd in (0, 1):
            np.testing.assert_array_equal(K.requantize_float(acc.astype(np.float64), cut, act, o, rnd),
                                          K.requantize(acc, cut, act, o, rnd))
    for a, g in zip(acc.tolist()[::50], got.tolist()[::50]):
        x = Fraction(a, 2 ** p)
        y = x * min(max(x + 3, 0), 6) / 6 * 2 ** o
        f = math.floor(y)
        want = f + 1 if y - f > Fraction(1, 2) or (y - f == Fraction(1, 2) and f % 2) else f
        assert g == max(-128, min(127, want))


def test_dwconv_deconv_pool_elew_upsample_against_loops():
    rng = np.random.default_rng(3)
    x = rng.integers(-128, 128, (6, 5, 4)).astype(np.int8)
    w = rng.integers(-128, 128, (4, 3, 3)).astype(np.int8)
    b = rng.integers(-1000, 1000, 4).astype(np.int32)
    got = K.dwconv(x, w, b, 3, 3, 1, 1, (1, 1, 1, 1), 0, 7, 1, 3, 0)
    full = np.zeros((4, 3, 3, 4), np.int8)
    for c in range(4):
        full[c, :, :, c] = w[c]
    np.testing.assert_array_equal(got, K.requantize(_naive_acc(x, full, b, 1, 1, (1, 1, 1, 1)), 7, 1, 3, 0))
    wd = rng.integers(-128, 128, (3, 2, 2, 4)).astype(np.int8)
    bd = rng.integers(-1000, 1000, 3).astype(np.int32)
    y = K.deconv(x, wd, bd, 2, 2, 0, 6, 0, 2, 1)
    acc = np.einsum("hwi,oabi->hawbo", x.astype(np.int64), wd.astype(np.int64))
    acc = acc.reshape(12, 10, 3) + bd
    np.testing.assert_array_equal(y, K.requantize(acc, 6, 0, 2, 1))
    mx = K.pool(x, 0, 2, 2, 2, 2, (0, 0, 0, 0), 1, 0, 0)
    assert mx[1, 1, 2] == x[2:4, 2:4, 2].max()
    avg = K.pool(x, 1, 3, 3, 1, 1, (0, 0, 0, 0), 7282, 16, 1)          # 7282/2^16 ≈ 1/9
    assert avg[0, 0, 0] == K.round_shift(np.array([int(x[:3, :3, 0].astype(np.int64).sum()) * 7282]), 16, 1)[0]
    a, c = x.reshape(-1), x[0, 0]
    e = K.elew(a, c, 1, 0, 0, 5, 0, 0, bcast_c=4)
    np.testing.assert_array_equal(e, K.saturate8(K.round_shift(a.astype(np.int64).reshape(-1, 4) * c, 5, 0)).reshape(-1))
    add = K.elew(a, a[::-1].copy(), 0, 1, 0, 1, 1, 0)
    np.testing.assert_array_equal(add, K.saturate8(K.round_shift(np.maximum((a.astype(np.int64) << 1) + a[::-1], 0), 1, 0)))
    up = K.upsample(x, 2, 3)
    assert up.shape == (12, 15, 4) and up[5, 14, 1] == x[2, 4, 1]
