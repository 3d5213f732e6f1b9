"""Atomic output directories: build in a sibling temp dir, then swap it into place.

Nothing half-written is ever left at the destination: on any error the temp dir is removed
and an existing destination is untouched.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from lsc.errors import LscInputError


def check_destination(dest: Path) -> None:
    if dest.exists() and not dest.is_dir():
        raise LscInputError(f"output path exists and is not a directory: {dest}")
    parent = dest.parent if str(dest.parent) else Path(".")
    if not parent.exists():
        raise LscInputError(f"output directory's parent does not exist: {parent}")


@contextmanager
def atomic_dir(dest: Path) -> Iterator[Path]:
    """Yield a temp dir beside ``dest``; on clean exit it replaces ``dest``."""
    dest = Path(dest)
    check_destination(dest)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        yield tmp
        if dest.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
            os.rmdir(old)
            os.rename(dest, old)
            os.rename(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write a single file atomically (temp file in the same dir, then rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
