"""Bit-for-bit equality of arrays and of named-array maps (NaN payloads and signed zeros
included): what the fault-injection outcome checks and the simulator's resumption compare."""

from __future__ import annotations

from typing import Mapping

import numpy as np


def same_bits(a, b) -> bool:
    """``a`` and ``b`` have the same dtype, shape and bytes."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(
        np.ascontiguousarray(a).reshape(-1).view(np.uint8),
        np.ascontiguousarray(b).reshape(-1).view(np.uint8))


def same_bit_maps(a: Mapping, b: Mapping) -> bool:
    """The same names, each with ``same_bits`` values."""
    return a.keys() == b.keys() and all(same_bits(a[k], b[k]) for k in a)
