"""The simulator's fast convolution paths against the int64 reference arithmetic: both GEMM
engines ("ort": ONNX Runtime's integer GEMM, "numpy": exact float BLAS), every activation and
rounding, the float32 / float64 / int64 exactness ranges, and whole models engine against
engine."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dpu_models import all_ops_model
from lsc.backends.dpu import kernels as K
from lsc.backends.dpu.backend import XmodelCompiler
from lsc.backends.dpu.container import read
from lsc.backends.dpu.simulator import Simulator

ENGINES = K.GEMM_ENGINES


def _ref_acc(x, w, bias, sh, sw, pads, shift_bias):
    """Exact aligned accumulator (docs/isa.md CONV) by loops over taps, in int64."""
    pt, pb, pl, pr = pads
    xp = np.pad(x.astype(np.int64), ((pt, pb), (pl, pr), (0, 0)))
    oc, kh, kw, _ = w.shape
    oh, ow = (xp.shape[0] - kh) // sh + 1, (xp.shape[1] - kw) // sw + 1
    acc = np.zeros((oh, ow, oc), np.int64)
    for a in range(kh):
        for b in range(kw):
            acc += xp[a:a + sh * (oh - 1) + 1:sh, b:b + sw * (ow - 1) + 1:sw] @ w[:, a, b, :].astype(np.int64).T
    return K._bias(acc, bias, shift_bias)


def _values(rng, kind: str, shape, lo=-128, hi=128):
    if kind == "min":
        return np.full(shape, -128, np.int8)
    if kind == "max":
        return np.full(shape, 127, np.int8)
    return rng.integers(lo, hi, shape).astype(np.int8)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10 ** 6), k=st.sampled_from([1, 2, 3]), s=st.sampled_from([1, 2]),
       ic=st.sampled_from([1, 5, 64, 130]), act=st.sampled_from(range(8)), rnd=st.sampled_from([0, 1]),
       sb=st.sampled_from([-3, -1, 0, 2]), cut=st.sampled_from([0, 1, 7, 13]),
       pos=st.sampled_from([-2, 0, 3]), xk=st.sampled_from(["rand", "min", "max"]),
       wk=st.sampled_from(["rand", "min", "max"]))
def test_conv_engines_equal_the_int64_reference(seed, k, s, ic, act, rnd, sb, cut, pos, xk, wk):
    if act in (2, 4, 5, 6, 7) and cut - min(sb, 0) + pos < 0:
        return                                    # operand rule: act_pos + cut >= 0 (isa._act_rules)
    rng = np.random.default_rng(seed)
    x = _values(rng, xk, (6, 7, ic))
    w = _values(rng, wk, (3, k, k, ic))
    b = rng.integers(-2 ** 14, 2 ** 14, 3).astype(np.int32)
    p = k // 2
    pads = (p, 0, p, p) if k > 1 else (0, 0, 0, 0)
    c = K.effective_cut(cut, sb)
    want = K.requantize(_ref_acc(x, w, b, s, s, pads, sb), c, act, pos, rnd)
    for engine in ENGINES:
        ws = K.Scratch(engine)
        got = K.conv(x, w, b, k, k, s, s, pads, sb, cut, act, pos, rnd, ws=ws)
        np.testing.assert_array_equal(got, want, err_msg=engine)
        out = np.zeros_like(want)
        K.conv(x, w, b, k, k, s, s, pads, sb, cut, act, pos, rnd, out=out, ws=ws)     # scratch reused
        np.testing.assert_array_equal(out, want, err_msg=engine)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("bias_bits, shift_bias, cut, kind", [
    (10, 0, 12, np.float32), (22, 0, 24, np.float64), (30, 0, 30, np.float64), (30, 24, 40, np.int64),
    (20, -16, 0, np.float64)])
def test_every_exactness_range(engine, bias_bits, shift_bias, cut, kind):
    """Small sums take float32, large biases float64, beyond 2^53 int64 (both engines); all
    equal the reference. K = 9 · 200 >= 1024 also leaves the static float32 bound."""
    rng = np.random.default_rng(bias_bits + shift_bias)
    x = rng.integers(-128, 128, (5, 5, 200)).astype(np.int8)
    w = rng.integers(-20, 20, (4, 3, 3, 200)).astype(np.int8)
    b = rng.integers(-2 ** bias_bits, 2 ** bias_bits, 4).astype(np.int32)
    c = K.effective_cut(cut, shift_bias)
    b_al, up = K._aligned_bias(b, shift_bias)
    assert K._exact_dtype(K._abs_rows(w.reshape(4, -1)), b_al, up, K.finish_for(0, c, 0, 0).offset()) == kind
    for act, pos in ((0, 0), (1, 0), (2, 0), (4, 2), (3, 0), (6, 2)):
        if act in (4, 6) and c + pos > 28:
            continue
        want = K.requantize(_ref_acc(x, w, b, 1, 1, (1, 1, 1, 1), shift_bias), c, act, pos, 0)
        got = K.conv(x, w, b, 3, 3, 1, 1, (1, 1, 1, 1), shift_bias, cut, act, pos, 0, ws=K.Scratch(engine))
        np.testing.assert_array_equal(got, want, err_msg=f"act {act}")


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10 ** 6), f=st.sampled_from([1, 2, 3]), act=st.sampled_from([0, 1, 2, 4, 5]),
       rnd=st.sampled_from([0, 1]), sb=st.sampled_from([-1, 0, 1]))
def test_deconv_engines_equal_the_int64_reference(seed, f, act, rnd, sb):
    rng = np.random.default_rng(seed)
    x = rng.integers(-128, 128, (3, 4, 9)).astype(np.int8)
    w = rng.integers(-128, 128, (5, f, f, 9)).astype(np.int8)
    b = rng.integers(-2 ** 12, 2 ** 12, 5).astype(np.int32)
    cut, pos = 9, 2
    acc = np.einsum("hwi,oabi->hawbo", x.astype(np.int64), w.astype(np.int64)).reshape(3 * f, 4 * f, 5)
    want = K.requantize(K._bias(acc, b, sb), K.effective_cut(cut, sb), act, pos, rnd)
    for engine in ENGINES:
        got = K.deconv(x, w, b, f, f, sb, cut, act, pos, rnd, ws=K.Scratch(engine))
        np.testing.assert_array_equal(got, want, err_msg=engine)


@pytest.mark.parametrize("act", [0, 1, 2, 4, 5, 6, 7])
@pytest.mark.parametrize("cut, pos, rnd", [(0, 0, 0), (1, 3, 1), (9, 4, 0), (9, 4, 1), (14, -3, 0), (3, 6, 1)])
def test_fused_finish_equals_requantize_on_every_accumulator(act, cut, pos, rnd):
    """The Finish (shift, half, offset, clip, table) against the reference for a dense range of
    accumulators around and far beyond the saturation points."""
    if act in (2, 4, 5, 6, 7) and cut + pos < 0:
        return
    fin = K.finish_for(act, cut, pos, rnd)
    if fin is None:                       # only an exact hard activation's table can be too large
        p = cut + pos
        assert act in (6, 7) and max(3 << p, 128 << cut) + (3 << p) + 1 > K.LUT_MAX
        return
    span = 1 << (cut + max(pos, 0) + 9)
    acc = np.concatenate([np.arange(-span, span, max(1, span >> 13)), np.arange(-4000, 4000),
                          np.array([-(2 ** 22), 2 ** 22 - 1])]).astype(np.int64)
    v = (acc + fin.offset()).astype(np.float64) * 2.0 ** -fin.s
    got = np.empty(acc.size, np.int8)
    K._finish(v, fin, got)
    np.testing.assert_array_equal(got, K.requantize(acc, cut, act, pos, rnd))


def test_unfused_activations_have_no_finish():
    assert K.finish_for(3, 8, 0, 0) is None                     # leaky: general path
    assert K.finish_for(6, 14, 6, 0) is None                    # exact hard-swish, table > LUT_MAX
    assert K.finish_for(4, 8, 20, 0) is None                    # table larger than LUT_MAX


@pytest.mark.parametrize("act", ["HardSwish", "Relu"])
def test_simulator_engines_give_identical_runs(act):
    _, q, feeds = all_ops_model(act=act, seed=3)
    for cfg in ({}, {"rounding": "even", "hardswish": "exact"}):
        blob, _ = XmodelCompiler().compile(q, cfg=cfg)
        xm = read(blob)
        caps = {}
        outs = {}
        for engine in ENGINES:
            caps[engine] = {}
            outs[engine] = Simulator(xm, gemm=engine).run(feeds, capture=caps[engine])
        assert caps["ort"].keys() == caps["numpy"].keys() and len(caps["ort"]) > 10
        for name in caps["ort"]:
            np.testing.assert_array_equal(caps["ort"][name], caps["numpy"][name], err_msg=name)
        for name in outs["ort"]:
            np.testing.assert_array_equal(outs["ort"][name], outs["numpy"][name], err_msg=name)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 10 ** 6), kind=st.sampled_from([0, 1]), sa=st.integers(0, 12), sb=st.integers(0, 12),
       so=st.integers(-3, 20), act=st.sampled_from([0, 1]), rnd=st.sampled_from([0, 1]),
       bc=st.sampled_from([0, 4]))
def test_elew_fast_path_equals_the_int64_reference(seed, kind, sa, sb, so, act, rnd, bc):
    rng = np.random.default_rng(seed)
    a = rng.integers(-128, 128, 48).astype(np.int8)
    a[:3] = (-128, 127, 0)
    b = rng.integers(-128, 128, bc or 48).astype(np.int8)
    a64, b64 = a.astype(np.int64), b.astype(np.int64)
    if bc:
        a64 = a64.reshape(-1, bc)
    acc = (a64 << sa) + (b64 << sb) if kind == 0 else a64 * b64
    if act == 1:
        acc = np.maximum(acc, 0)
    want = K.saturate8(K.round_shift(acc, so, rnd)).reshape(-1)
    np.testing.assert_array_equal(K.elew(a, b, kind, sa, sb, so, act, rnd, bc), want)
    out = np.zeros(48, np.int8)
    K.elew(a, b, kind, sa, sb, so, act, rnd, bc, out=out)
    np.testing.assert_array_equal(out, want)


def test_conv_plan_reads_its_operands_at_every_call():
    """A bound plan (as the simulator keeps one per instruction) sees changed input, weight
    and bias bytes: its cached weight layout is rebuilt when the bank's weights change."""
    rng = np.random.default_rng(11)
    x = rng.integers(-128, 128, (6, 6, 16)).astype(np.int8)
    w = rng.integers(-128, 128, (8, 3, 3, 16)).astype(np.int8)
    b = rng.integers(-500, 500, 8).astype(np.int32)
    out = np.empty((6, 6, 8), np.int8)
    plan = K.ConvPlan(x, w, b, 3, 3, 1, 1, (1, 1, 1, 1), 0, 9, 4, 3, 0, K.Scratch())
    for change in (None, "w", "x", "b", "w"):
        if change == "w":
            w[rng.integers(0, 8), 1, 1, rng.integers(0, 16)] ^= np.int8(0x40)
        elif change == "x":
            x[2, 3, 5] ^= np.int8(0x20)
        elif change == "b":
            b[3] += 1000
        plan(out)
        want = K.requantize(_ref_acc(x, w, b, 1, 1, (1, 1, 1, 1), 0), 9, 4, 3, 0)
        np.testing.assert_array_equal(out, want, err_msg=str(change))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10 ** 6), kh=st.integers(1, 6), kw=st.integers(1, 6), sh=st.integers(1, 3),
       sw=st.integers(1, 3), p=st.integers(0, 2))
def test_separable_max_pool_equals_the_window_max(seed, kh, kw, sh, sw, p):
    rng = np.random.default_rng(seed)
    x = rng.integers(-128, 128, (9, 8, 3)).astype(np.int8)
    pt, pl = min(p, kh - 1), min(p, kw - 1)
    xp = np.pad(x, ((pt, pt), (pl, pl), (0, 0)), constant_values=-128)
    oh, ow = (xp.shape[0] - kh) // sh + 1, (xp.shape[1] - kw) // sw + 1
    want = np.array([[xp[i * sh:i * sh + kh, j * sw:j * sw + kw].max(axis=(0, 1)) for j in range(ow)]
                     for i in range(oh)], np.int8)
    np.testing.assert_array_equal(K.pool(x, 0, kh, kw, sh, sw, (pt, pt, pl, pl), 1, 0, 0), want)
