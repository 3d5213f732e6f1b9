"""Synthetic YOLOv8-seg raw outputs with a realistic score structure, for tests and benchmarks.

``synthetic_raw_outputs`` draws, with a seeded generator: every anchor a random box near its
grid cell and low background class scores (Beta(1, 40): almost all below 0.1), a sprinkle of
weak false positives just above a 0.25 threshold, and ``num_objects`` objects, each a
cluster of ``cluster`` anchors around it with jittered, heavily overlapping boxes and high
scores for mostly the object's class. Prototypes and coefficients are Gaussian, scaled so
the masks are blobs rather than noise.
"""

from __future__ import annotations

import numpy as np

from lsc.tasks.yoloseg.postprocess import STRIDES


def anchor_centres(input_hw: tuple[int, int], strides=STRIDES) -> tuple[np.ndarray, np.ndarray]:
    """(A, 2) anchor centres in pixels and (A,) strides, in export order."""
    H, W = input_hw
    pts, st = [], []
    for s in strides:
        ys, xs = np.meshgrid(np.arange(H // s), np.arange(W // s), indexing="ij")
        pts.append(np.stack([(xs.ravel() + 0.5) * s, (ys.ravel() + 0.5) * s], axis=1))
        st.append(np.full(xs.size, s))
    return np.concatenate(pts).astype(np.float32), np.concatenate(st).astype(np.float32)


def synthetic_raw_outputs(input_hw=(640, 640), num_classes=80, num_masks=32, num_objects=20, cluster=12,
                          weak_fraction=0.02, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """(output0 (1, 4+nc+nm, A), output1 (1, nm, H/4, W/4)) float32, deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    H, W = input_hw
    centres, strides = anchor_centres(input_hw)
    A = centres.shape[0]
    nc, nm = num_classes, num_masks
    out = np.zeros((4 + nc + nm, A), dtype=np.float32)
    out[0:2] = (centres + rng.uniform(-0.5, 0.5, size=(A, 2)) * strides[:, None]).T
    out[2:4] = (strides[:, None] * rng.uniform(1.0, 4.0, size=(A, 2))).T
    out[4 : 4 + nc] = rng.beta(1.0, 40.0, size=(nc, A))
    weak = rng.random(A) < weak_fraction
    out[4 + rng.integers(0, nc, size=int(weak.sum())), np.flatnonzero(weak)] = rng.uniform(0.26, 0.4, size=int(weak.sum()))
    for _ in range(num_objects):
        cls = int(rng.integers(0, nc))
        ow, oh = rng.uniform(0.05, 0.35) * W, rng.uniform(0.05, 0.35) * H
        ox, oy = rng.uniform(ow / 2, W - ow / 2), rng.uniform(oh / 2, H - oh / 2)
        near = np.argsort(np.hypot(centres[:, 0] - ox, centres[:, 1] - oy), kind="stable")[:cluster]
        jit = rng.normal(0.0, 0.04, size=(near.size, 4))
        out[0, near] = ox + jit[:, 0] * ow
        out[1, near] = oy + jit[:, 1] * oh
        out[2, near] = ow * (1 + jit[:, 2])
        out[3, near] = oh * (1 + jit[:, 3])
        lab = np.where(rng.random(near.size) < 0.85, cls, rng.integers(0, nc, size=near.size))
        out[4 + lab, near] = rng.uniform(0.5, 0.95, size=near.size)
        out[4 + nc :, near] = rng.normal(0.0, 1.0, size=(nm, 1)) + rng.normal(0.0, 0.1, size=(nm, near.size))
    out[4 + nc :, :] += rng.normal(0.0, 0.3, size=(nm, A)) * (out[4 + nc :, :] == 0)
    protos = rng.normal(0.0, 1.0, size=(nm, H // 4, W // 4)).astype(np.float32)
    # smooth the prototypes a little so masks are blobs
    protos = (protos + np.roll(protos, 1, 1) + np.roll(protos, 1, 2) + np.roll(protos, (1, 1), (1, 2))) * 0.5
    return out[None], protos[None].astype(np.float32)
