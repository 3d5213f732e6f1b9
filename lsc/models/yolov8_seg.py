"""YOLOv8-seg in plain torch, layer for layer like ultralytics' ``yolov8-seg.yaml``.

Backbone: Conv(3x3 s2) ×2, C2f, Conv s2, C2f ×6, Conv s2, C2f ×6, Conv s2, C2f ×3, SPPF.
Neck (PAN): Upsample(nearest ×2) + Concat + C2f twice top-down, Conv(3x3 s2) + Concat +
C2f twice bottom-up. Head: ``Segment`` = ultralytics ``Detect`` (per level two 3x3 Convs
then a 1x1 conv for 4·reg_max box logits and nc class logits, DFL with reg_max=16) plus
``Proto`` (Conv 3x3, ConvTranspose 2x2 s2, Conv 3x3, Conv 1x1 → 32 prototypes at stride
4) and a per-level branch for 32 mask coefficients.

Scaling (ultralytics ``parse_model``): a layer's channels are
``make_divisible(min(c, max_ch) * width, 8)``, a block repeated n > 1 times is repeated
``max(round(n * depth), 1)`` times. Variants: n (0.33, 0.25, 1024), s (0.33, 0.50, 1024),
m (0.67, 0.75, 768). With nc=80, m has 27,285,968 parameters, 27,268,704 after Conv+BN
fusion (ultralytics' fused YOLOv8m-seg summary, exactly); n has 3,404,320 fused.

Outputs (like an ultralytics ONNX export): ``output0`` (N, 4+nc+32, A) = [cx, cy, w, h
in input pixels, sigmoid class scores, 32 mask coefficients], A = Σ H/s·W/s over strides
8, 16, 32; ``output1`` (N, 32, H/4, W/4) prototypes. The decode (anchors from arange +
meshgrid of the feature map shapes, DFL softmax expectation, dist2bbox, × stride) is part
of the forward, computed from tensor shapes, so a dynamic export (``set_dynamic(True)``)
carries Shape/Gather/Range ops exactly like ultralytics'; by default sizes are read as
Python ints and a static export holds the anchors as constants.

Attention (``attention=``), inserted after each of the four neck C2f blocks, hidden width
max(C/4, 8), inner activation ReLU in both forms:
- ``'se'``: y = x · gate(W2 · relu(W1 · GAP(x) + b1) + b2), gate sigmoid or hardsigmoid;
- ``'additive'`` (DPU-ready, no product of two activations): y = x + Resize_nearest(
  W2 · relu(W1 · GAP(x) + b1) + b2) back to H×W by integer scale factors.
"""

from __future__ import annotations

import math
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from lsc.errors import LscInputError
from lsc.models.init import calibration_batch, seeded_init, single_thread

VARIANTS: dict[str, tuple[float, float, int]] = {
    "n": (0.33, 0.25, 1024),
    "s": (0.33, 0.50, 1024),
    "m": (0.67, 0.75, 768),
}
ACTS = ("silu", "hardswish", "relu")
ATTENTIONS = (None, "se", "additive")
GATES = ("sigmoid", "hardsigmoid")
STRIDES = (8, 16, 32)


def make_divisible(x: float, divisor: int = 8) -> int:
    return int(math.ceil(x / divisor) * divisor)


def make_act(act: str) -> nn.Module:
    if act == "silu":
        return nn.SiLU()
    if act == "hardswish":
        return nn.Hardswish()
    if act == "relu":
        return nn.ReLU()
    raise LscInputError(f"unknown activation {act!r}; expected one of {ACTS}")


class Conv(nn.Module):
    """Conv2d (no bias, 'same' padding) + BatchNorm2d(eps=1e-3) + activation."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, act: str = "silu"):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2, bias=False)
        self.bn = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.act = make_act(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class Bottleneck(nn.Module):
    def __init__(self, c1: int, c2: int, shortcut: bool, act: str):
        super().__init__()
        self.cv1 = Conv(c1, c2, 3, 1, act)
        self.cv2 = Conv(c2, c2, 3, 1, act)
        self.add = shortcut and c1 == c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C2f(nn.Module):
    """CSP bottleneck with 2 convs: split cv1's output in halves, chain n Bottlenecks on
    the second half, concat every intermediate, fuse with cv2."""

    def __init__(self, c1: int, c2: int, n: int, shortcut: bool, act: str):
        super().__init__()
        self.c = int(c2 * 0.5)
        self.cv1 = Conv(c1, 2 * self.c, 1, 1, act)
        self.cv2 = Conv((2 + n) * self.c, c2, 1, 1, act)
        self.m = nn.ModuleList(Bottleneck(self.c, self.c, shortcut, act) for _ in range(n))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = list(self.cv1(x).split((self.c, self.c), 1))
        for m in self.m:
            y.append(m(y[-1]))
        return self.cv2(torch.cat(y, 1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained 5x5 max pools, concat, 1x1 conv."""

    def __init__(self, c1: int, c2: int, k: int, act: str):
        super().__init__()
        c_ = c1 // 2
        self.cv1 = Conv(c1, c_, 1, 1, act)
        self.cv2 = Conv(c_ * 4, c2, 1, 1, act)
        self.m = nn.MaxPool2d(k, 1, k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = [self.cv1(x)]
        for _ in range(3):
            y.append(self.m(y[-1]))
        return self.cv2(torch.cat(y, 1))


class SqueezeExcite(nn.Module):
    """y = x · gate(conv1x1(relu(conv1x1(GAP(x))))), gate ∈ {sigmoid, hardsigmoid}."""

    def __init__(self, c: int, reduction: int = 4, gate: str = "sigmoid"):
        super().__init__()
        if gate not in GATES:
            raise LscInputError(f"unknown gate {gate!r}; expected one of {GATES}")
        hidden = max(c // reduction, 8)
        self.fc1 = nn.Conv2d(c, hidden, 1)
        self.fc2 = nn.Conv2d(hidden, c, 1)
        self.gate = nn.Sigmoid() if gate == "sigmoid" else nn.Hardsigmoid()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = F.adaptive_avg_pool2d(x, 1)
        return x * self.gate(self.fc2(F.relu(self.fc1(s))))


class AdditiveAttention(nn.Module):
    """y = x + Resize_nearest(conv1x1(relu(conv1x1(GAP(x))))) to x's H×W.

    The 1×1 projection is broadcast back by a nearest Resize with static integer scale
    factors (H, W) taken at trace time, so the exported graph has GlobalAveragePool,
    Conv, Relu, Conv, Resize, Add: no Expand and no product of two activations. With
    ``dynamic_resize = True`` the Resize takes its output size from Shape(x) instead,
    which keeps a dynamic-shape export correct at every H×W.
    """

    def __init__(self, c: int, reduction: int = 4):
        super().__init__()
        hidden = max(c // reduction, 8)
        self.fc1 = nn.Conv2d(c, hidden, 1)
        self.fc2 = nn.Conv2d(hidden, c, 1)
        self.dynamic_resize = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.fc2(F.relu(self.fc1(F.adaptive_avg_pool2d(x, 1))))
        if self.dynamic_resize:
            return x + F.interpolate(p, size=x.shape[2:], mode="nearest")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            h, w = int(x.shape[2]), int(x.shape[3])
        return x + F.interpolate(p, scale_factor=(float(h), float(w)), mode="nearest")


def make_attention(kind: str | None, c: int, gate: str) -> nn.Module:
    if kind is None:
        return nn.Identity()
    if kind == "se":
        return SqueezeExcite(c, gate=gate)
    if kind == "additive":
        return AdditiveAttention(c)
    raise LscInputError(f"unknown attention {kind!r}; expected one of {ATTENTIONS}")


def dims(t: torch.Tensor, static: bool) -> tuple:
    """``t.shape`` as traced sizes (Shape/Gather in an export) or, with ``static``, as
    Python ints (constants in an export)."""
    if not static:
        return tuple(t.shape)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return tuple(int(d) for d in t.shape)


class DFL(nn.Module):
    """Distribution focal loss integral: softmax over reg_max bins, expectation via a
    frozen 1x1 conv with weights 0..reg_max-1."""

    def __init__(self, c1: int = 16):
        super().__init__()
        self.conv = nn.Conv2d(c1, 1, 1, bias=False).requires_grad_(False)
        self.conv.frozen = True
        self.conv.weight.data[:] = torch.arange(c1, dtype=torch.float).view(1, c1, 1, 1)
        self.c1 = c1
        self.static = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, a = dims(x, self.static)
        return self.conv(x.view(b, 4, self.c1, a).transpose(2, 1).softmax(1)).view(b, 4, a)


class Proto(nn.Module):
    """Mask prototypes: Conv 3x3, ConvTranspose 2x2 s2 (×2 up), Conv 3x3, Conv 1x1."""

    def __init__(self, c1: int, c_: int, c2: int, act: str):
        super().__init__()
        self.cv1 = Conv(c1, c_, 3, 1, act)
        self.upsample = nn.ConvTranspose2d(c_, c_, 2, 2, 0, bias=True)
        self.cv2 = Conv(c_, c_, 3, 1, act)
        self.cv3 = Conv(c_, c2, 1, 1, act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cv3(self.cv2(self.upsample(self.cv1(x))))


def make_anchors(feats: list[torch.Tensor], strides: tuple[int, ...], offset: float = 0.5,
                 static: bool = False):
    """Anchor centres (A, 2) in grid units and their strides (A, 1), from feature shapes.

    Traced with ``static=False`` the sizes stay tensor-valued (Shape/Gather/Range/... in
    an export); ``static=True`` reads them as Python ints so the anchors trace as
    constants (what ultralytics' static export, with anchors cached by a dry run, holds).
    """
    points, stride_list = [], []
    dtype = feats[0].dtype
    for f, stride in zip(feats, strides):
        h, w = dims(f, static)[2:]
        sx = torch.arange(end=w, dtype=dtype) + offset
        sy = torch.arange(end=h, dtype=dtype) + offset
        sy, sx = torch.meshgrid(sy, sx, indexing="ij")
        points.append(torch.stack((sx, sy), -1).view(-1, 2))
        stride_list.append(torch.full((h * w, 1), stride, dtype=dtype))
    return torch.cat(points), torch.cat(stride_list)


def dist2bbox(distance: torch.Tensor, anchors: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """(left, top, right, bottom) distances from anchor points → (cx, cy, w, h)."""
    lt, rb = distance.split((2, 2), dim)
    x1y1 = anchors - lt
    x2y2 = anchors + rb
    return torch.cat(((x1y1 + x2y2) / 2, x2y2 - x1y1), dim)


class Segment(nn.Module):
    """ultralytics Detect + Segment head in export form (decoded boxes, sigmoid scores)."""

    def __init__(self, nc: int, nm: int, npr: int, ch: tuple[int, ...], act: str, reg_max: int = 16):
        super().__init__()
        self.nc, self.nm, self.reg_max = nc, nm, reg_max
        self.nl = len(ch)
        self.no = nc + 4 * reg_max
        c2 = max(16, ch[0] // 4, 4 * reg_max)
        c3 = max(ch[0], min(nc, 100))
        c4 = max(ch[0] // 4, nm)
        self.cv2 = nn.ModuleList(
            nn.Sequential(Conv(x, c2, 3, 1, act), Conv(c2, c2, 3, 1, act), nn.Conv2d(c2, 4 * reg_max, 1))
            for x in ch)
        self.cv3 = nn.ModuleList(
            nn.Sequential(Conv(x, c3, 3, 1, act), Conv(c3, c3, 3, 1, act), nn.Conv2d(c3, nc, 1))
            for x in ch)
        self.cv4 = nn.ModuleList(
            nn.Sequential(Conv(x, c4, 3, 1, act), Conv(c4, c4, 3, 1, act), nn.Conv2d(c4, nm, 1))
            for x in ch)
        self.proto = Proto(ch[0], npr, nm, act)
        self.dfl = DFL(reg_max)
        self.dynamic = False

    def forward(self, x: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.proto(x[0])
        bs = dims(p, not self.dynamic)[0]
        mc = torch.cat([self.cv4[i](x[i]).view(bs, self.nm, -1) for i in range(self.nl)], 2)
        feats = [torch.cat((self.cv2[i](x[i]), self.cv3[i](x[i])), 1) for i in range(self.nl)]
        x_cat = torch.cat([f.view(bs, self.no, -1) for f in feats], 2)
        anchors, strides = (t.transpose(0, 1) for t in make_anchors(feats, STRIDES, 0.5, static=not self.dynamic))
        box, cls = x_cat.split((4 * self.reg_max, self.nc), 1)
        dbox = dist2bbox(self.dfl(box), anchors.unsqueeze(0), dim=1) * strides
        return torch.cat((dbox, cls.sigmoid(), mc), 1), p


class YOLOv8Seg(nn.Module):
    """The whole network; ``forward(images) -> (output0, output1)``."""

    def __init__(self, nc: int = 80, width: float = 0.25, depth: float = 0.33, max_ch: int = 1024,
                 act: str = "silu", attention: str | None = None, gate: str = "sigmoid"):
        super().__init__()
        if act not in ACTS:
            raise LscInputError(f"unknown activation {act!r}; expected one of {ACTS}")
        if attention not in ATTENTIONS:
            raise LscInputError(f"unknown attention {attention!r}; expected one of {ATTENTIONS}")
        if nc < 1:
            raise LscInputError(f"nc must be >= 1, got {nc}")

        def ch(c: int) -> int:
            return make_divisible(min(c, max_ch) * width, 8)

        def rep(n: int) -> int:
            return max(round(n * depth), 1) if n > 1 else n

        self.nc, self.act_name, self.attention = nc, act, attention
        c64, c128, c256, c512, c1024 = ch(64), ch(128), ch(256), ch(512), ch(1024)
        # backbone
        self.b0 = Conv(3, c64, 3, 2, act)
        self.b1 = Conv(c64, c128, 3, 2, act)
        self.b2 = C2f(c128, c128, rep(3), True, act)
        self.b3 = Conv(c128, c256, 3, 2, act)
        self.b4 = C2f(c256, c256, rep(6), True, act)            # P3/8
        self.b5 = Conv(c256, c512, 3, 2, act)
        self.b6 = C2f(c512, c512, rep(6), True, act)            # P4/16
        self.b7 = Conv(c512, c1024, 3, 2, act)
        self.b8 = C2f(c1024, c1024, rep(3), True, act)
        self.b9 = SPPF(c1024, c1024, 5, act)                    # P5/32
        # neck (PAN)
        self.up = nn.Upsample(scale_factor=2.0, mode="nearest")
        self.h12 = C2f(c1024 + c512, c512, rep(3), False, act)
        self.a12 = make_attention(attention, c512, gate)
        self.h15 = C2f(c512 + c256, c256, rep(3), False, act)
        self.a15 = make_attention(attention, c256, gate)
        self.h16 = Conv(c256, c256, 3, 2, act)
        self.h18 = C2f(c256 + c512, c512, rep(3), False, act)
        self.a18 = make_attention(attention, c512, gate)
        self.h19 = Conv(c512, c512, 3, 2, act)
        self.h21 = C2f(c512 + c1024, c1024, rep(3), False, act)
        self.a21 = make_attention(attention, c1024, gate)
        self.head = Segment(nc, 32, ch(256), (c256, c512, c1024), act)

    def set_dynamic(self, dynamic: bool) -> None:
        """Trace shape-dependent parts from tensor shapes (``True``: dynamic exports; anchors
        and additive-attention Resize sizes come from Shape ops) or from Python ints
        (``False``, the default: they trace as constants). Eager results are identical."""
        self.head.dynamic = dynamic
        self.head.dfl.static = not dynamic
        for m in self.modules():
            if isinstance(m, AdditiveAttention):
                m.dynamic_resize = dynamic

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.b2(self.b1(self.b0(images)))
        p3 = self.b4(self.b3(x))
        p4 = self.b6(self.b5(p3))
        p5 = self.b9(self.b8(self.b7(p4)))
        h12 = self.a12(self.h12(torch.cat((self.up(p5), p4), 1)))
        h15 = self.a15(self.h15(torch.cat((self.up(h12), p3), 1)))
        h18 = self.a18(self.h18(torch.cat((self.h16(h15), h12), 1)))
        h21 = self.a21(self.h21(torch.cat((self.h19(h18), p5), 1)))
        return self.head([h15, h18, h21])


@torch.no_grad()
def _init_head_biases(model: YOLOv8Seg, gen: torch.Generator, calib: torch.Tensor) -> None:
    """Box logits: bias ≈ 1.0 (ultralytics ``bias_init``, seeded jitter so no two
    initializers are identical: the exporter would dedupe them into Identity nodes).
    Class logits, per level, data-dependent: the final 1x1 conv is rescaled so that on
    ``calib`` its logits have mean -4.6 (prior 0.01) and std 2, so an untrained model puts
    a few percent of anchors over a 0.25 score threshold: NMS and mask decode get work."""
    head = model.head
    for seq in head.cv2:
        seq[-1].bias.copy_(1.0 + 0.1 * torch.randn(seq[-1].bias.shape, generator=gen))
    captured: list[torch.Tensor] = []
    hooks = [seq[-1].register_forward_hook(lambda m, i, o: captured.append(o)) for seq in head.cv3]
    for seq in head.cv3:
        seq[-1].bias.zero_()
    model(calib)
    for h in hooks:
        h.remove()
    for seq, logits in zip(head.cv3, captured):
        last = seq[-1]
        # float16-rounded so float summation order (threads, machine) rarely changes bytes
        scale = (2.0 / logits.std().clamp_min(1e-6)).half().float()
        last.weight.mul_(scale)
        shift = (-4.6 - logits.mean() * scale).half().float()
        last.bias.copy_(shift + 0.3 * torch.randn(last.bias.shape, generator=gen))


def build_yolov8_seg(variant: str = "n", nc: int = 80, act: str = "silu", attention: str | None = None,
                     seed: int = 0, width: float | None = None, depth: float | None = None,
                     gate: str = "sigmoid", max_ch: int | None = None,
                     calib_size: int = 256) -> YOLOv8Seg:
    """A seeded, eval-mode YOLOv8-seg. ``width``/``depth``/``max_ch`` override the variant's
    multipliers (tiny test models: ``width=0.0625``). BN stats are data-dependent and
    seeded (``lsc.models.init.seeded_init``) from one batch of 2 × 3 × calib_size².
    """
    if variant not in VARIANTS:
        raise LscInputError(f"unknown variant {variant!r}; expected one of {sorted(VARIANTS)}")
    if calib_size % 32:
        raise LscInputError(f"calib_size must be a multiple of 32, got {calib_size}")
    d, w, mc = VARIANTS[variant]
    model = YOLOv8Seg(nc=nc, width=w if width is None else width, depth=d if depth is None else depth,
                      max_ch=mc if max_ch is None else max_ch, act=act, attention=attention, gate=gate)
    with single_thread():
        seeded_init(model, seed, (2, 3, calib_size, calib_size))
        gen = torch.Generator().manual_seed(seed + 1)
        _init_head_biases(model, gen, calibration_batch(2, calib_size, calib_size, gen))
    return model.eval()
