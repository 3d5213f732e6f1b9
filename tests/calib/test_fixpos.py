import numpy as np
import pytest

from lsc.calib import fixpos
from lsc.calib.observers import AbsHistogram, ChannelMean


def test_nonoverflow_is_finest_non_clipping_position():
    for amax in [0.001, 0.3, 1.0, 1.5, 127 / 64, 2.0, 100.0, 1000.0]:
        p = fixpos.nonoverflow_pos(amax)
        assert 127 * 2.0 ** -p >= amax
        assert 127 * 2.0 ** -(p + 1) < amax
    assert fixpos.nonoverflow_pos(1.0) == 6
    assert fixpos.nonoverflow_pos(0.0) == fixpos.DEFAULT_POS


def test_minmse_prefers_finer_position_for_outlier_heavy_data():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 0.05, 100000), [4.0]]).astype(np.float32)
    h = AbsHistogram()
    h.update(x)
    p_no = fixpos.activation_pos(h, "nonoverflow")
    p_mse = fixpos.activation_pos(h, "minmse")
    assert p_no == fixpos.nonoverflow_pos(4.0)
    assert p_no < p_mse <= p_no + fixpos.MINMSE_EXTRA


def test_std_round_and_weight_quantization_bit_exact():
    v = np.array([0.5, 1.5, 2.5, -0.5, -1.5, 0.49, -2.51])
    assert fixpos.std_round(v).tolist() == [1, 2, 3, -1, -2, 0, -3]
    w = np.array([0.25, -0.25, 1.0, -1.0, 0.0078125 * 0.5, 3.0], np.float32)
    q = fixpos.quantize_weight(w, 7)
    assert q.dtype == np.int8
    assert q.tolist() == [32, -32, 127, -128, 1, 127]
    b, sat = fixpos.quantize_bias(np.array([1.0, -2.0 ** 20, 1e12]), 12)
    assert b.dtype == np.int32 and b.tolist() == [4096, -(2 ** 31), 2 ** 31 - 1] and sat == 2


def test_histogram_is_order_independent_and_merges_exactly():
    rng = np.random.default_rng(1)
    chunks = [rng.normal(0, s, 5000).astype(np.float32) for s in (0.1, 3.0, 0.5, 20.0)]
    a, b = AbsHistogram(256), AbsHistogram(256)
    for c in chunks:
        a.update(c)
    for c in reversed(chunks):
        b.update(c)
    one = AbsHistogram(256)
    one.update(np.concatenate(chunks))
    assert a.exp == b.exp == one.exp
    assert np.array_equal(a.counts, one.counts) and np.array_equal(b.counts, one.counts)
    h1, h2 = AbsHistogram(256), AbsHistogram(256)
    h1.update(chunks[0])
    h2.update(chunks[3])
    both = AbsHistogram(256)
    both.update(np.concatenate([chunks[0], chunks[3]]))
    assert np.array_equal(h1.merged(h2).counts, both.counts)


def test_zeros_then_values():
    h = AbsHistogram(64)
    h.update(np.zeros(10, np.float32))
    h.update(np.array([0.0, 1.0], np.float32))
    assert h.counts.sum() == 12 and h.counts[0] == 11 and h.exp == 1


def test_channel_mean_exact_and_order_independent():
    rng = np.random.default_rng(2)
    ys = [rng.normal(0, 1, (1, 3, 4, 4)).astype(np.float32) for _ in range(5)]
    a, b = ChannelMean(), ChannelMean()
    for y in ys:
        a.update(y)
    for y in ys[::-1]:
        b.update(y)
    assert a.mean().tolist() == b.mean().tolist()
    ref = np.mean([y.astype(np.float64).mean(axis=(0, 2, 3)) for y in ys], axis=0)
    np.testing.assert_allclose(a.mean(), ref, atol=1e-11)


@pytest.mark.parametrize("wpos,ipos,opos,want", [(7, 6, 5, 7), (3, 2, 8, 6), (12, 10, 2, 8)])
def test_shift_cut_adjustment(wpos, ipos, opos, want):
    got = fixpos.conv_weight_pos_for_shift(wpos, ipos, opos)
    assert got == want and 0 <= got + ipos - opos <= 16
