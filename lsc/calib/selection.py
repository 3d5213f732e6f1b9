"""Choosing K calibration candidates out of a pool of N, independent of ids and order.

Every method orders candidates by content (sha256 of the feed, ``sources.content_key``)
before anything else, so renaming or shuffling the files cannot change the choice.

- ``avis``: top-K by s_i among eligible candidates (see ``avis.py``), ties broken by key.
- ``random`` (the baseline): ``numpy.random.default_rng(seed)`` draws K without
  replacement from the pool sorted by key.
- ``kcenter`` (coverage, label-free, deterministic): each eligible candidate is described
  by its per-layer log-variances z_i = log(mean_c Var(A_l)(x_i) + 1e-12), standardized
  per layer; greedy farthest-point k-center starts from the top-s_i candidate and adds
  the candidate farthest (Euclidean) from the chosen set, ties by key. It spreads the
  calibration set over the activation-statistics space instead of its high-variance tail.
"""

from __future__ import annotations

import numpy as np

from lsc.errors import LscInputError

METHODS = ("avis", "random", "kcenter")


def _check(k: int, n: int):
    if k <= 0:
        raise LscInputError(f"--calib-size must be positive, got {k}")
    if k > n:
        raise LscInputError(f"--calib-size {k} is larger than the calibration pool ({n} candidates)")


def select_random(keys: list[str], k: int, seed: int) -> list[int]:
    _check(k, len(keys))
    order = sorted(range(len(keys)), key=lambda i: keys[i])
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(order), size=k, replace=False)
    return sorted(order[int(p)] for p in picks)


def select_avis(scores: list[float], ok: list[bool], keys: list[str], k: int) -> list[int]:
    _check(k, len(keys))
    cand = [i for i in range(len(keys)) if ok[i]]
    cand.sort(key=lambda i: (-scores[i], keys[i]))
    return sorted(cand[:k])


def select_kcenter(terms: list[np.ndarray], scores: list[float], ok: list[bool],
                   keys: list[str], k: int) -> list[int]:
    _check(k, len(keys))
    cand = sorted((i for i in range(len(keys)) if ok[i]), key=lambda i: keys[i])
    if not cand:
        return []
    z = np.log(np.array([terms[i] for i in cand], dtype=np.float64) + 1e-12)
    sd = z.std(axis=0)
    z = (z - z.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    first = min(range(len(cand)), key=lambda j: (-scores[cand[j]], keys[cand[j]]))
    chosen = [first]
    dist = np.linalg.norm(z - z[first], axis=1)
    while len(chosen) < min(k, len(cand)):
        best = max(range(len(cand)), key=lambda j: (dist[j], -j) if j not in chosen else (-1.0, 0))
        chosen.append(best)
        dist = np.minimum(dist, np.linalg.norm(z - z[best], axis=1))
    return sorted(cand[j] for j in chosen)
