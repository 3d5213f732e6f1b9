"""numpy's OpenBLAS thread count, held at one inside the numpy-only fitting loops.

Used by ``lsc.calib.reconstruct`` (AdaRound) and ``lsc.passes.silu_reconstruct``: their
matmuls are small, so a second BLAS thread gains little and, on a shared machine, spins
waiting for a core; one thread also makes the sums' order, and so the fitted bytes,
independent of the machine's core count.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
from typing import Callable


@functools.lru_cache(maxsize=1)
def openblas() -> tuple[Callable, Callable] | None:
    """(get_num_threads, set_num_threads) of the OpenBLAS numpy has loaded (found in
    /proc/self/maps; numpy's wheels bundle scipy-openblas, whose symbols carry a prefix and
    a ``64_`` suffix), or None where there is none (another BLAS, not Linux)."""
    try:
        with open("/proc/self/maps") as f:
            libs = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower()
                           and ln.split()[-1].startswith("/")})
    except OSError:
        return None
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre, suf in (("scipy_openblas", "64_"), ("scipy_openblas", ""), ("openblas", "64_"),
                         ("openblas", "")):
            get, put = f"{pre}_get_num_threads{suf}", f"{pre}_set_num_threads{suf}"
            if hasattr(lib, get) and hasattr(lib, put):
                return getattr(lib, get), getattr(lib, put)
    return None


@contextlib.contextmanager
def one_blas_thread():
    """numpy's BLAS on one thread inside: the gradient steps' matmuls are small (at most a
    few hundred rows by a few thousand), where a second OpenBLAS thread gains little on an
    idle machine and, on a shared one, spins waiting for a core (10-30x slower measured
    on the 2-core box under load; docs/calibration.md). One thread also makes the sums'
    order independent of the machine's core count. Yields the setting (1, or None when
    the BLAS is not an OpenBLAS it can find)."""
    blas = openblas()
    if blas is None:
        yield None
        return
    get, put = blas
    before = int(get())
    put(1)
    try:
        yield 1
    finally:
        put(before)
