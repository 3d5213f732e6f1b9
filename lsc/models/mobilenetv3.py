"""MobileNetV3-small-style backbone with a small conv head (like a PaddleOCR detector).

Body (Howard et al. 2019, MobileNetV3-Small table): a 3x3 s2 stem (16 ch, hardswish),
eleven inverted residual blocks — 1x1 expand conv + BN + act, k×k depthwise conv + BN
+ act, optional squeeze-excitation, 1x1 project conv + BN, residual add when stride 1
and channels match — then a 1x1 conv to 576 channels (BN + hardswish).

Head: Conv 3x3 (→ 48) + BN + ReLU, ConvTranspose 2x2 s2 + BN + ReLU, Conv 1x1 → 1,
Sigmoid: a probability map ``maps`` (N, 1, H/16, W/16), DB-detector style.

Activations are spelled the way PaddleOCR / opset-11 exports spell them:
- hardswish(x) = x · clip(x + 3, 0, 6) / 6 written out (Add, Clip, Mul, Div in ONNX);
- SE: y = x · hardsigmoid(conv1x1(relu(conv1x1(GAP(x))))) with torch's HardSigmoid
  (alpha 1/6, beta 0.5; one ``HardSigmoid`` node).
``scale`` multiplies every channel count (rounded to multiples of 8) for tiny tests.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from lsc.errors import LscInputError
from lsc.models.init import seeded_init, single_thread
from lsc.models.yolov8_seg import make_divisible

# kernel, expansion channels, output channels, SE, activation, stride
SMALL_CONFIG: tuple[tuple[int, int, int, bool, str, int], ...] = (
    (3, 16, 16, True, "relu", 2),
    (3, 72, 24, False, "relu", 2),
    (3, 88, 24, False, "relu", 1),
    (5, 96, 40, True, "hardswish", 2),
    (5, 240, 40, True, "hardswish", 1),
    (5, 240, 40, True, "hardswish", 1),
    (5, 120, 48, True, "hardswish", 1),
    (5, 144, 48, True, "hardswish", 1),
    (5, 288, 96, True, "hardswish", 2),
    (5, 576, 96, True, "hardswish", 1),
    (5, 576, 96, True, "hardswish", 1),
)


class ManualHardSwish(nn.Module):
    """x · clip(x + 3, 0, 6) / 6, spelled out so the export is Add/Clip/Mul/Div."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.clamp(x + 3.0, 0.0, 6.0) / 6.0


def _act(name: str) -> nn.Module:
    if name == "relu":
        return nn.ReLU()
    if name == "hardswish":
        return ManualHardSwish()
    if name == "none":
        return nn.Identity()
    raise LscInputError(f"unknown activation {name!r}")


class ConvBNAct(nn.Module):
    def __init__(self, c1: int, c2: int, k: int, s: int, act: str, groups: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(c2)
        self.act = _act(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class SEHardSigmoid(nn.Module):
    """y = x · hardsigmoid(conv1x1(relu(conv1x1(GAP(x)))))."""

    def __init__(self, c: int, reduction: int = 4):
        super().__init__()
        hidden = make_divisible(c / reduction, 8)
        self.fc1 = nn.Conv2d(c, hidden, 1)
        self.fc2 = nn.Conv2d(hidden, c, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = F.adaptive_avg_pool2d(x, 1)
        return x * F.hardsigmoid(self.fc2(F.relu(self.fc1(s))))


class InvertedResidual(nn.Module):
    def __init__(self, c1: int, exp: int, c2: int, k: int, se: bool, act: str, s: int):
        super().__init__()
        layers: list[nn.Module] = []
        if exp != c1:
            layers.append(ConvBNAct(c1, exp, 1, 1, act))
        layers.append(ConvBNAct(exp, exp, k, s, act, groups=exp))
        if se:
            layers.append(SEHardSigmoid(exp))
        layers.append(ConvBNAct(exp, c2, 1, 1, "none"))
        self.block = nn.Sequential(*layers)
        self.residual = s == 1 and c1 == c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + y if self.residual else y


class MobileNetV3Det(nn.Module):
    """MobileNetV3-small body + DB-style head; ``forward(images) -> maps``."""

    def __init__(self, scale: float = 1.0):
        super().__init__()
        if scale <= 0:
            raise LscInputError(f"scale must be > 0, got {scale}")

        def ch(c: int) -> int:
            return make_divisible(c * scale, 8)

        c = ch(16)
        self.stem = ConvBNAct(3, c, 3, 2, "hardswish")
        blocks = []
        for k, exp, out, se, act, s in SMALL_CONFIG:
            blocks.append(InvertedResidual(c, ch(exp), ch(out), k, se, act, s))
            c = ch(out)
        self.blocks = nn.Sequential(*blocks)
        c_last = ch(576)
        self.last = ConvBNAct(c, c_last, 1, 1, "hardswish")
        c_head = ch(48)
        self.head_conv = ConvBNAct(c_last, c_head, 3, 1, "relu")
        self.head_up = nn.ConvTranspose2d(c_head, c_head, 2, 2, bias=False)
        self.head_bn = nn.BatchNorm2d(c_head)
        self.head_out = nn.Conv2d(c_head, 1, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.last(self.blocks(self.stem(images)))
        x = F.relu(self.head_bn(self.head_up(self.head_conv(x))))
        return torch.sigmoid(self.head_out(x))


def build_mobilenetv3(seed: int = 0, scale: float = 1.0, calib_size: int = 256) -> MobileNetV3Det:
    """A seeded, eval-mode MobileNetV3Det with data-dependent BN stats
    (``lsc.models.init.seeded_init``, one batch of 2 × 3 × calib_size²)."""
    if calib_size % 32:
        raise LscInputError(f"calib_size must be a multiple of 32, got {calib_size}")
    model = MobileNetV3Det(scale=scale)
    with single_thread():
        seeded_init(model, seed, (2, 3, calib_size, calib_size))
    return model.eval()
