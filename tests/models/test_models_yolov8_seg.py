"""YOLOv8-seg torch definition: architecture fidelity, seeded init, decode math."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from lsc.errors import LscInputError
from lsc.models.init import single_thread, smooth_noise
from lsc.models.yolov8_seg import (VARIANTS, AdditiveAttention, SqueezeExcite, YOLOv8Seg,
                                   build_yolov8_seg, dist2bbox, make_anchors)

TINY = dict(nc=2, width=0.0625)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    with single_thread():
        yield


def fused_params(model: nn.Module) -> int:
    """Parameter count after Conv+BN fusion (what ultralytics prints for ``(fused)``):
    each BN's gamma+beta (2C) becomes one conv bias (C)."""
    bn = sum(m.num_features for m in model.modules() if isinstance(m, nn.BatchNorm2d))
    return sum(p.numel() for p in model.parameters()) - bn


@pytest.mark.parametrize("variant, expected", [("n", 3_404_320), ("m", 27_268_704)])
def test_param_count_matches_ultralytics_fused_summary(variant, expected):
    # ultralytics: "YOLOv8n-seg summary (fused): 195 layers, 3404320 parameters",
    #              "YOLOv8m-seg summary (fused): ... 27,268,704 parameters" (nc=80).
    d, w, mc = VARIANTS[variant]
    model = YOLOv8Seg(nc=80, width=w, depth=d, max_ch=mc)
    assert fused_params(model) == expected
    if variant == "m":
        total = sum(p.numel() for p in model.parameters())
        assert abs(total - 27.2e6) / 27.2e6 < 0.02


def test_same_seed_same_weights_other_seed_differs():
    a = build_yolov8_seg("n", seed=0, **TINY).state_dict()
    b = build_yolov8_seg("n", seed=0, **TINY).state_dict()
    c = build_yolov8_seg("n", seed=1, **TINY).state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())


def test_batchnorm_stats_are_nontrivial():
    model = build_yolov8_seg("n", **TINY)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(bns) > 50
    for bn in bns:
        assert not torch.allclose(bn.running_mean, torch.zeros_like(bn.running_mean))
        assert not torch.allclose(bn.running_var, torch.ones_like(bn.running_var))
        assert not torch.allclose(bn.weight, torch.ones_like(bn.weight))
        assert (bn.running_var > 0).all()


def test_dfl_weights_survive_init():
    model = build_yolov8_seg("n", **TINY)
    w = model.head.dfl.conv.weight.detach().flatten()
    assert torch.equal(w, torch.arange(16, dtype=torch.float32))


@pytest.mark.parametrize("kwargs", [dict(), dict(attention="se"), dict(attention="additive"),
                                    dict(act="relu"), dict(act="hardswish", attention="se",
                                                           gate="hardsigmoid")])
def test_output_shapes_and_sane_activation_spread(kwargs):
    model = build_yolov8_seg("n", **TINY, **kwargs)
    x = smooth_noise(1, 64, 96, torch.Generator().manual_seed(7))
    with torch.no_grad():
        out0, out1 = model(x)
    anchors = 8 * 12 + 4 * 6 + 2 * 3
    assert out0.shape == (1, 4 + 2 + 32, anchors)
    assert out1.shape == (1, 32, 16, 24)
    assert torch.isfinite(out0).all() and torch.isfinite(out1).all()
    scores = out0[0, 4:6]
    assert ((scores >= 0) & (scores <= 1)).all()
    wh = out0[0, 2:4]
    assert (wh > 0).all() and (wh < 31 * 32).all()  # DFL: each side in [0, 15] * stride
    for t in (out0[0, 6:], out1):
        assert 0.02 < float(t.std()) < 50.0


def test_n_variant_at_320_has_some_detections_and_bounded_outputs():
    model = build_yolov8_seg("n", nc=2, attention="se", calib_size=256)
    x = torch.rand(1, 3, 320, 320, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        out0, out1 = model(x)
    frac = float((out0[0, 4:6] > 0.25).float().mean())
    assert 0.0 < frac < 0.5
    assert float(out1.abs().max()) < 1e3


def test_eager_result_does_not_depend_on_dynamic_flag():
    model = build_yolov8_seg("n", attention="additive", **TINY)
    x = smooth_noise(1, 64, 64, torch.Generator().manual_seed(1))
    with torch.no_grad():
        static = model(x)
        model.set_dynamic(True)
        dynamic = model(x)
    for a, b in zip(static, dynamic):
        assert torch.equal(a, b)


def test_attention_blocks_are_inserted_after_the_four_neck_c2f():
    se = build_yolov8_seg("n", attention="se", **TINY)
    add = build_yolov8_seg("n", attention="additive", **TINY)
    assert sum(isinstance(m, SqueezeExcite) for m in se.modules()) == 4
    assert sum(isinstance(m, AdditiveAttention) for m in add.modules()) == 4


def test_make_anchors_and_dist2bbox_match_numpy():
    feats = [torch.zeros(1, 1, 2, 3), torch.zeros(1, 1, 1, 2)]
    points, strides = make_anchors(feats, (8, 16))
    ys, xs = np.meshgrid(np.arange(2) + 0.5, np.arange(3) + 0.5, indexing="ij")
    ref = np.concatenate([np.stack([xs.ravel(), ys.ravel()], -1), [[0.5, 0.5], [1.5, 0.5]]])
    np.testing.assert_array_equal(points.numpy(), ref)
    np.testing.assert_array_equal(strides.numpy().ravel(), [8] * 6 + [16] * 2)
    dist = torch.tensor([[[1.0], [2.0], [3.0], [4.0]]])  # l, t, r, b for one anchor
    anchor = torch.tensor([[[10.0], [20.0]]])
    box = dist2bbox(dist, anchor).numpy().ravel()
    np.testing.assert_allclose(box, [(9 + 13) / 2, (18 + 24) / 2, 4, 6])


@pytest.mark.parametrize("kwargs, word", [(dict(act="gelu"), "activation"),
                                          (dict(attention="cbam"), "attention"),
                                          (dict(variant="x"), "variant"),
                                          (dict(nc=0), "nc"),
                                          (dict(attention="se", gate="tanh"), "gate")])
def test_bad_arguments_raise_input_error(kwargs, word):
    with pytest.raises(LscInputError, match=word):
        build_yolov8_seg(**{"variant": "n", **TINY, **kwargs})
