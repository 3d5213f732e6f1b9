"""The campaign database (SQLite, one file): settings, strata, storages and one row per
finished fault. Rows are written by one process, committed batch by batch, so a killed
campaign loses only the faults in flight; ``--resume`` runs the planned faults it lacks."""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path
from typing import Iterable

from lsc.errors import LscInputError
from lsc.inject.engine import Result
from lsc.inject.faults import Fault, Stratum
from lsc.inject.host import HOST_STORAGES

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE strata (id INTEGER PRIMARY KEY, key TEXT NOT NULL, storage TEXT, layer TEXT, bit INTEGER,
                     live_exposure REAL NOT NULL, population INTEGER NOT NULL, n INTEGER NOT NULL);
CREATE TABLE storages (name TEXT PRIMARY KEY, bytes INTEGER NOT NULL, live_exposure REAL NOT NULL,
                       total_exposure REAL NOT NULL);
CREATE TABLE faults (id INTEGER PRIMARY KEY, stratum INTEGER NOT NULL, idx INTEGER NOT NULL,
                     frame INTEGER NOT NULL, storage TEXT NOT NULL, byte INTEGER NOT NULL,
                     bit INTEGER NOT NULL, width INTEGER NOT NULL, step INTEGER NOT NULL,
                     layer TEXT NOT NULL, outcome TEXT NOT NULL, reason TEXT NOT NULL,
                     steps INTEGER NOT NULL, converged INTEGER);
"""


def create(path: Path, meta: dict, strata: Iterable[Stratum], storages: Iterable[tuple]) -> None:
    """A new database at ``path`` (written beside it, then renamed into place)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    con = sqlite3.connect(tmp)
    try:
        con.executescript(_SCHEMA)
        con.executemany("INSERT INTO meta VALUES (?, ?)",
                        [(k, json.dumps(v, sort_keys=True)) for k, v in {**meta, "schema": SCHEMA_VERSION}.items()])
        con.executemany("INSERT INTO strata VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                        [(s.index, s.key, s.storage, s.layer, s.bit, s.live_exposure, s.population, s.n)
                         for s in strata])
        con.executemany("INSERT INTO storages VALUES (?, ?, ?, ?)", list(storages))
        con.commit()
    finally:
        con.close()
    os.replace(tmp, path)


def connect(path: Path) -> sqlite3.Connection:
    """An existing campaign database; LscInputError when it is not one."""
    if not Path(path).is_file():
        raise LscInputError(f"campaign database {path} not found")
    try:
        con = sqlite3.connect(f"file:{path}?mode=rw", uri=True)
        con.execute("SELECT key, value FROM meta").fetchall()
    except sqlite3.Error:
        raise LscInputError(f"{path} is not an lsc inject campaign database") from None
    return con


def meta(con: sqlite3.Connection) -> dict:
    return {k: json.loads(v) for k, v in con.execute("SELECT key, value FROM meta")}


def done_ids(con: sqlite3.Connection) -> set[int]:
    return {i for (i,) in con.execute("SELECT id FROM faults")}


def write(con: sqlite3.Connection, faults: dict[int, Fault], results: Iterable[Result]) -> int:
    rows = []
    for r in results:
        f = faults[r.fault_id]
        rows.append((f.id, f.stratum, f.index, f.frame, f.storage, f.byte, f.bit, f.width, f.step, f.layer,
                     r.outcome.value, r.reason, r.steps, r.converged))
    con.executemany("INSERT INTO faults VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
    con.commit()
    return len(rows)


def host_layers(con: sqlite3.Connection) -> frozenset[str]:
    """The ``layer`` names of the campaign's host-storage faults (host buffers and stages:
    no DPU layer)."""
    return frozenset(r for (r,) in con.execute(
        f"SELECT DISTINCT layer FROM faults WHERE storage IN ({','.join('?' * len(HOST_STORAGES))})",
        HOST_STORAGES))


def rows(con: sqlite3.Connection, table: str) -> list[tuple]:
    """Every row of ``table`` in key order (what a determinism check compares)."""
    order = {"meta": "key", "storages": "name"}.get(table, "id")
    return con.execute(f"SELECT * FROM {table} ORDER BY {order}").fetchall()
