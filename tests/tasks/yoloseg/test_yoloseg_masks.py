"""Mask reconstruction: the windowed path equals the straightforward full-frame path."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lsc.errors import LscInputError
from lsc.tasks.yoloseg.masks import MaskAssembler
from lsc.tasks.yoloseg.reference import reference_masks


def case(rng, input_hw, proto_hw, n, nm=8):
    H, W = input_hw
    ph, pw = proto_hw
    protos = rng.normal(0, 1, size=(nm, ph, pw)).astype(np.float32)
    coeffs = rng.normal(0, 1, size=(n, nm)).astype(np.float32)
    c = rng.uniform(-0.1, 1.1, size=(n, 2)) * (W, H)
    wh = rng.uniform(0.0, 0.6, size=(n, 2)) * (W, H)
    boxes = np.concatenate([c - wh / 2, c + wh / 2], axis=1).astype(np.float32)
    boxes[0] = (0, 0, W, H)  # whole frame
    boxes[1] = (3.0, 5.0, 3.5, 5.2)  # inside one proto pixel or empty
    return protos, coeffs, boxes


def assert_masks_equal(ours, protos, coeffs, boxes, input_hw, mode="native"):
    ref, prob = reference_masks(protos, coeffs, boxes, input_hw, return_prob=True, mode=mode)
    diff = ours != ref
    # float32 matmul order may differ from the full-frame GEMM: allow flips only on the edge
    edge = 0.0 if mode == "native" else 0.5
    assert not np.any(diff & (np.abs(prob - edge) > 1e-5))
    assert diff.sum() <= 2


SIZES = [((64, 64), (16, 16)), ((96, 128), (24, 32)), ((64, 96), (8, 24)), ((96, 96), (32, 32)), ((60, 100), (16, 20))]


@pytest.mark.parametrize("mode", ["native", "proto"])
@pytest.mark.parametrize("input_hw,proto_hw", SIZES)
def test_matches_reference(input_hw, proto_hw, mode):
    rng = np.random.default_rng(sum(input_hw) + sum(proto_hw))
    asm = MaskAssembler(input_hw, proto_hw, 8, 40, mode=mode)
    for _ in range(3):  # reuse of slots: stale pixels from the previous frame must be cleared
        protos, coeffs, boxes = case(rng, input_hw, proto_hw, int(rng.integers(2, 40)))
        ours = asm.run(protos, coeffs, boxes, len(boxes))
        assert ours.shape == (len(boxes),) + input_hw and ours.dtype == bool
        assert_masks_equal(ours, protos, coeffs, boxes, input_hw, mode)


def test_native_and_proto_modes_differ_and_native_crops_at_input_resolution():
    rng = np.random.default_rng(7)
    protos = rng.normal(0, 1, size=(8, 16, 16)).astype(np.float32)
    coeffs = np.zeros((1, 8), np.float32)
    protos[0] = 5.0  # every logit positive: the mask is exactly the box's pixels
    coeffs[0, 0] = 1.0
    box = np.array([[5.2, 9.0, 13.0, 22.5]], np.float32)  # not on the 4-pixel proto grid
    nat = MaskAssembler((64, 64), (16, 16), 8, 1, mode="native").run(protos, coeffs, box, 1)[0]
    want = np.zeros((64, 64), bool)
    want[9:23, 6:13] = True  # integer pixels with x1 <= x < x2, y1 <= y < y2
    np.testing.assert_array_equal(nat, want)
    pro = MaskAssembler((64, 64), (16, 16), 8, 1, mode="proto").run(protos, coeffs, box, 1)[0]
    assert (pro != want).any()  # the proto crop rounds the box to 4-pixel steps


def test_unknown_mode_is_rejected():
    with pytest.raises(LscInputError, match="mask mode"):
        MaskAssembler((64, 64), (16, 16), 4, 2, mode="retina")


def test_windowed_only_for_power_of_two_ratios():
    assert MaskAssembler((64, 64), (16, 16), 4, 2).windowed
    assert MaskAssembler((64, 128), (32, 16), 4, 2).windowed
    assert not MaskAssembler((96, 96), (32, 32), 4, 2).windowed
    assert not MaskAssembler((60, 100), (16, 20), 4, 2).windowed


@pytest.mark.parametrize("r", [2, 4, 8])
def test_window_resize_is_bit_identical_to_full_frame(r):
    """The premise of the windowed path: a zero-ringed window resized by r equals the frame."""
    rng = np.random.default_rng(r)
    ph, pw = 20, 28
    for _ in range(20):
        y0, x0 = int(rng.integers(0, ph - 1)), int(rng.integers(0, pw - 1))
        y1, x1 = int(rng.integers(y0 + 1, ph + 1)), int(rng.integers(x0 + 1, pw + 1))
        frame = np.zeros((ph, pw), np.float32)
        frame[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0), dtype=np.float32)
        full = cv2.resize(frame, (pw * r, ph * r), interpolation=cv2.INTER_LINEAR)
        a, b, c, d = max(y0 - 1, 0), min(y1 + 1, ph), max(x0 - 1, 0), min(x1 + 1, pw)
        win = cv2.resize(np.ascontiguousarray(frame[a:b, c:d]), ((d - c) * r, (b - a) * r), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_array_equal(win, full[a * r : b * r, c * r : d * r])
        outside = np.ones_like(full, dtype=bool)
        outside[a * r : b * r, c * r : d * r] = False
        assert not full[outside].any()


def test_no_detections():
    asm = MaskAssembler((64, 64), (16, 16), 4, 3)
    out = asm.run(np.zeros((4, 16, 16), np.float32), np.zeros((3, 4), np.float32), np.zeros((3, 4), np.float32), 0)
    assert out.shape == (0, 64, 64)
