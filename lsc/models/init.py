"""Seeded, data-dependent initialisation for the untrained test models.

Random conv weights alone make activations shrink or blow up layer after layer, and a
BatchNorm left at mean 0 / var 1 / gamma 1 / beta 0 is folded away as an identity, so
neither exercises the compiler realistically. ``seeded_init`` therefore:

1. draws every conv weight from torch's default (kaiming-uniform) init under
   ``torch.manual_seed(seed)``;
2. draws BN affine params: gamma ~ U(0.6, 1.4), beta ~ N(0, 0.2);
3. runs ONE training-mode forward over a seeded batch (half smooth noise, half white
   noise images, ``calibration_batch``) with every
   BN's momentum set to 1.0, so each BN's running mean/var become the statistics of the
   activations it actually sees (like a trained network's), then multiplies them by
   seeded factors (mean + N(0, 0.05)·std, var · U(0.8, 1.25)) so they are not exactly
   the batch statistics;
4. rounds running stats to float16-representable values. Builders run all of this
   under ``single_thread()``, so the float summation order is fixed too.

After this, eval-mode activations after each BN are ~N(beta, gamma²) per channel:
no exploding or vanishing signal, and BN folding changes every conv.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch
from torch import nn


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch on one intra-op thread, then restore the previous count.

    One thread makes every float reduction run in the same order on any machine (so the
    seeded init gives the same bits everywhere) and, on a small shared box, avoids
    thread spin-waits: a tiny model builds in ~0.2 s CPU instead of ~4 s.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def smooth_noise(batch: int, height: int, width: int, generator: torch.Generator) -> torch.Tensor:
    """Images in [0, 1]: coarse noise upsampled bilinearly plus fine grain (seeded)."""
    coarse = torch.rand(batch, 3, max(height // 8, 1), max(width // 8, 1), generator=generator)
    img = nn.functional.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
    img = img + 0.1 * torch.randn(batch, 3, height, width, generator=generator)
    return img.clamp(0.0, 1.0)


def calibration_batch(batch: int, height: int, width: int, generator: torch.Generator) -> torch.Tensor:
    """``batch`` images: the first half smooth noise (natural-image-like), the rest white
    uniform noise (what tests often feed), so BN statistics cover both."""
    n_smooth = max(batch - batch // 2, 1)
    parts = [smooth_noise(n_smooth, height, width, generator)]
    if batch > n_smooth:
        parts.append(torch.rand(batch - n_smooth, 3, height, width, generator=generator))
    return torch.cat(parts)


@torch.no_grad()
def seeded_init(model: nn.Module, seed: int, calib_shape: tuple[int, int, int, int],
                reset: bool = True) -> nn.Module:
    """Initialise ``model`` deterministically from ``seed`` (see module docstring).

    ``calib_shape`` is the (N, 3, H, W) of the calibration batch; H and W must be valid
    inputs of the model. ``reset`` re-draws conv/linear params from the seed first.
    Returns the model in eval mode.
    """
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    if reset:
        for m in model.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)) and not getattr(m, "frozen", False):
                m.reset_parameters()
    for bn in bns:
        bn.weight.copy_(torch.empty_like(bn.weight).uniform_(0.6, 1.4, generator=gen))
        bn.bias.copy_(torch.randn(bn.bias.shape, generator=gen) * 0.2)
    momenta = [bn.momentum for bn in bns]
    for bn in bns:
        bn.momentum = 1.0
    model.train()
    model(calibration_batch(calib_shape[0], calib_shape[2], calib_shape[3], generator=gen))
    model.eval()
    for bn, mom in zip(bns, momenta):
        bn.momentum = mom
        std = bn.running_var.clamp_min(1e-6).sqrt()
        mean = bn.running_mean + torch.randn(bn.running_mean.shape, generator=gen) * 0.05 * std
        var = bn.running_var * torch.empty_like(bn.running_var).uniform_(0.8, 1.25, generator=gen)
        bn.running_mean.copy_(mean.half().float())
        bn.running_var.copy_(var.clamp_min(1e-4).half().float())
    return model
