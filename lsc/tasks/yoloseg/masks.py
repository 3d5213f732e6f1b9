"""Instance-mask reconstruction from YOLO-seg prototypes, on preallocated buffers.

Two definitions (``reference.py`` spells both out over whole frames). For detection i with
coefficients c_i (nm,), prototypes P (nm, ph, pw) and box (x1, y1, x2, y2) in input pixels:

``mode="native"`` (the default; ultralytics' ``process_mask_native`` / ``retina_masks``):

    logit_i = c_i . P                                          at proto resolution
    up_i    = bilinear resize of logit_i to (H, W)             (cv2.INTER_LINEAR, half-pixel centres)
    mask_i[y, x] = up_i[y, x] > 0  and  x1 <= x < x2  and  y1 <= y < y2   (integer pixel indices)

i.e. sigmoid(up_i) > 0.5, cropped at input resolution. Windowed when H = r_y ph and
W = r_x pw with r powers of two: the output rectangle is x in [ceil(x1), ceil(x2)) clipped
to the frame (likewise y); output row y = q r + m reads proto rows floor((y + 0.5) / r - 0.5)
and the next one, both in [q - 1, q + 1], so the proto window [y0 // r - 1, (y1 - 1) // r + 2)
(clipped) resized by exactly r gives the rectangle's pixels bit-identically to resizing the
whole frame (same fractional weights; where the window is clipped at the frame edge, both
replicate the same border row).

``mode="proto"`` (ultralytics' ``process_mask``, cropping at proto resolution):

    prob_i = sigmoid(c_i . P)                                  at proto resolution
    crop   : prob_i[y, x] = 0 unless y1' <= y < y2' and x1' <= x < x2'
             with the box scaled to proto pixels, x' = x * float32(pw / W), y' = y * float32(ph / H)
    up_i   = bilinear resize of prob_i to (H, W)               (cv2.INTER_LINEAR, half-pixel centres)
    mask_i = up_i > 0.5

Cropping at proto resolution rounds each box to 4-pixel steps before the resize blurs it:
small instances lose most of their mask (on the 320² lunar test split, instances under
64 px score mask mAP50-95 0.020 this way and 0.154 natively; all instances 0.404 vs 0.595).

Only the box matters: outside the crop the probability is exactly 0, so the work is done on
a window. Integer pixels with y1' <= y < y2' are y in [ceil(y1'), ceil(y2')), clipped to the
image. When H = r_y ph and W = r_x pw with r_y, r_x powers of two (YOLO: r = 4), the window is
the crop grown by one zero pixel per side (clipped to the image), and it is resized by the
same factor r to the output rectangle it covers. That is bit-identical to resizing the full
frame: with scale 1/r exact, every output pixel inside the rectangle has the same source
pixels and weights, the ones that fall past the window edge read zeros either way, and
every output pixel outside the rectangle interpolates zeros only. Otherwise the window is
the whole prototype frame, resized to (H, W) (the same result, only slower).

Buffers: the (max_det, H, W) bool mask stack, window scratch at proto and input resolution,
and each slot's last written rectangle (cleared before the slot is reused), so a frame
writes into memory that already exists. Every numpy call runs on contiguous arrays or a
plain copy, which keeps numpy's iterator from allocating buffers.
"""

from __future__ import annotations

import cv2
import numpy as np

from lsc.errors import LscInputError


def _pow2_ratio(big: int, small: int) -> int:
    """r when big == r * small with r a power of two, else 0."""
    if small <= 0 or big % small:
        return 0
    r = big // small
    return r if r & (r - 1) == 0 else 0


MASK_MODES = ("native", "proto")


class MaskAssembler:
    """Builds ``masks[:k]`` (bool, input resolution) for k detections, reusing all memory."""

    def __init__(self, input_hw: tuple[int, int], proto_hw: tuple[int, int], num_masks: int, max_det: int,
                 mode: str = "native") -> None:
        if mode not in MASK_MODES:
            raise LscInputError(f"mask mode must be one of {MASK_MODES}, got {mode!r}")
        self.mode = mode
        H, W = (int(v) for v in input_hw)
        ph, pw = (int(v) for v in proto_hw)
        if min(H, W, ph, pw, num_masks, max_det) < 1:
            raise LscInputError(f"mask assembler needs positive sizes, got input {input_hw}, proto {proto_hw}")
        self.H, self.W, self.ph, self.pw = H, W, ph, pw
        self.num_masks = int(num_masks)
        self.max_det = int(max_det)
        self.ratio_x = np.float32(pw / W)
        self.ratio_y = np.float32(ph / H)
        ry, rx = _pow2_ratio(H, ph), _pow2_ratio(W, pw)
        self.windowed = bool(ry and rx)
        self.ry, self.rx = ry, rx
        self.masks = np.zeros((self.max_det, H, W), dtype=bool)
        self._dirty = np.zeros((self.max_det, 4), dtype=np.int64)  # y0, y1, x0, x1 last written
        self._win = np.zeros(ph * pw, dtype=np.float32)
        self._up = np.zeros(H * W, dtype=np.float32)
        self._bin = np.zeros(H * W, dtype=bool)
        self._bf = np.zeros(4 * self.max_det, dtype=np.float32)
        self._bi = np.zeros(4 * self.max_det, dtype=np.int64)
        self._half = np.float32(0.5)
        self._one = np.float32(1.0)
        self._zero = np.float32(0.0)

    def crop_bounds(self, boxes: np.ndarray, k: int) -> np.ndarray:
        """(4, k) int64 rows x0, y0, x1, y1: the crop is [y0, y1) x [x0, x1) in proto pixels."""
        return self._bounds(boxes, k, (self.ratio_x, self.ratio_y), (self.pw, self.ph))

    def output_bounds(self, boxes: np.ndarray, k: int) -> np.ndarray:
        """(4, k) int64 rows x0, y0, x1, y1: the native crop [y0, y1) x [x0, x1) in input pixels."""
        return self._bounds(boxes, k, None, (self.W, self.H))

    def _bounds(self, boxes: np.ndarray, k: int, ratio, lim) -> np.ndarray:
        """ceil(box coordinate [* ratio]) clipped to [0, lim], as int64 rows x0, y0, x1, y1."""
        bf = self._bf[: 4 * k].reshape(4, k)
        for c in range(4):
            row = bf[c]
            if ratio is None:
                np.ceil(boxes[:k, c], out=row)
            else:
                np.multiply(boxes[:k, c], ratio[c % 2], out=row)
                np.ceil(row, out=row)
            np.fmax(row, 0.0, out=row)
            np.fmin(row, lim[c % 2], out=row)
        bi = self._bi[: 4 * k].reshape(4, k)
        np.copyto(bi, bf, casting="unsafe")
        return bi

    def run(self, protos: np.ndarray, coeffs: np.ndarray, boxes: np.ndarray, k: int) -> np.ndarray:
        """Masks for the first k detections; returns a view ``masks[:k]``.

        ``protos`` (nm, ph, pw) float32 C-contiguous; ``coeffs`` (>=k, nm) float32 C-contiguous;
        ``boxes`` (>=k, 4) float32 xyxy in input pixels.
        """
        if k > self.max_det:
            raise LscInputError(f"{k} detections exceed max_det {self.max_det}")
        if k == 0:
            return self.masks[:0]
        native = self.mode == "native"
        bi = self.output_bounds(boxes, k) if native else self.crop_bounds(boxes, k)
        one = self._native_one if native else self._proto_one
        masks = self.masks
        with np.errstate(over="ignore"):  # proto: exp(-logit) may overflow to inf, sigmoid 0
            for i in range(k):
                x0, y0, x1, y1 = bi.item(0, i), bi.item(1, i), bi.item(2, i), bi.item(3, i)
                if y1 <= y0 or x1 <= x0:  # empty crop: an all-false mask
                    self._clear(masks[i], i, (0, 0, 0, 0))
                    continue
                one(protos, coeffs[i], masks[i], i, x0, y0, x1, y1)
        return masks[:k]

    def _clear(self, plane: np.ndarray, i: int, keep: tuple[int, int, int, int]) -> None:
        """Reset slot i's last written rectangle unless ``keep`` (Y0, Y1, X0, X1) covers it."""
        dirty = self._dirty
        oy0, oy1, ox0, ox1 = dirty.item(i, 0), dirty.item(i, 1), dirty.item(i, 2), dirty.item(i, 3)
        Y0, Y1, X0, X1 = keep
        if oy1 > oy0 and not (Y0 <= oy0 and oy1 <= Y1 and X0 <= ox0 and ox1 <= X1):
            plane[oy0:oy1, ox0:ox1] = False
        dirty[i, 0], dirty[i, 1], dirty[i, 2], dirty[i, 3] = Y0, Y1, X0, X1

    def _native_one(self, protos, coeff, plane, i, x0, y0, x1, y1) -> None:
        """Slot i's native mask; [y0, y1) x [x0, x1) is its non-empty crop in input pixels."""
        ry, rx = self.ry, self.rx
        if self.windowed:
            a, b = max(y0 // ry - 1, 0), min((y1 - 1) // ry + 2, self.ph)
            c, d = max(x0 // rx - 1, 0), min((x1 - 1) // rx + 2, self.pw)
            Y0, X0 = a * ry, c * rx
            uh, uw = (b - a) * ry, (d - c) * rx
        else:
            a, b, c, d = 0, self.ph, 0, self.pw
            Y0, X0, uh, uw = 0, 0, self.H, self.W
        wh, ww = b - a, d - c
        win = self._win[: wh * ww].reshape(wh, ww)
        np.matmul(coeff, protos[:, a:b, c:d].transpose(1, 0, 2), out=win)
        up = self._up[: uh * uw].reshape(uh, uw)
        cv2.resize(win, (uw, uh), dst=up, interpolation=cv2.INTER_LINEAR)
        self._clear(plane, i, (y0, y1, x0, x1))
        binw = self._bin[: uh * uw].reshape(uh, uw)
        np.greater(up, self._zero, out=binw)
        np.copyto(plane[y0:y1, x0:x1], binw[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0])

    def _proto_one(self, protos, coeff, plane, i, x0, y0, x1, y1) -> None:
        """Slot i's proto-mode mask; [y0, y1) x [x0, x1) is its non-empty crop in proto pixels."""
        ph, pw, H, W = self.ph, self.pw, self.H, self.W
        ry, rx = self.ry, self.rx
        if self.windowed:
            a, b = max(y0 - 1, 0), min(y1 + 1, ph)
            c, d = max(x0 - 1, 0), min(x1 + 1, pw)
            Y0, Y1, X0, X1 = a * ry, b * ry, c * rx, d * rx
        else:
            a, b, c, d = 0, ph, 0, pw
            Y0, Y1, X0, X1 = 0, H, 0, W
        wh, ww = b - a, d - c
        win = self._win[: wh * ww].reshape(wh, ww)
        win.fill(-np.inf)  # sigmoid(-inf) = 0: the crop
        np.matmul(coeff, protos[:, y0:y1, x0:x1].transpose(1, 0, 2), out=win[y0 - a : y1 - a, x0 - c : x1 - c])
        np.negative(win, out=win)
        np.exp(win, out=win)
        np.add(win, self._one, out=win)
        np.reciprocal(win, out=win)
        uh, uw = Y1 - Y0, X1 - X0
        up = self._up[: uh * uw].reshape(uh, uw)
        cv2.resize(win, (uw, uh), dst=up, interpolation=cv2.INTER_LINEAR)
        self._clear(plane, i, (Y0, Y1, X0, X1))
        if uh == H and uw == W:
            np.greater(up, self._half, out=plane)
        else:
            binw = self._bin[: uh * uw].reshape(uh, uw)
            np.greater(up, self._half, out=binw)
            np.copyto(plane[Y0:Y1, X0:X1], binw)
