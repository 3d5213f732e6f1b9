"""`lsc inject run --mitigations tmr --tmr-ranking DB|criticality`: tmr's layer ranking from a
campaign database of the same binary or from `lsc criticality`; a bad database is one line,
exit 2, no database written."""

from __future__ import annotations

import json
import re

import pytest

from inject_fixtures import compile_small
from lsc.cli import main
from lsc.inject import mitigations as M
from lsc.inject.campaign import Config, prepare, run, sha256_of
from tests.analysis.conftest import write_record


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tmr_ranking")
    out, other = compile_small(tmp, 0), compile_small(tmp, 1)
    write_record(out)
    ranked = tmp / "unmitigated.db"
    run(prepare(out, ranked, Config(n=6, frames=1, storages=("PARAM", "FMAP")), resume=False))
    foreign = tmp / "other.db"
    run(prepare(other, foreign, Config(n=1, frames=1, storages=("PARAM",)), resume=False))
    mitigated = tmp / "mitigated.db"
    run(prepare(out, mitigated, Config(n=1, frames=1, storages=("PARAM",), mitigations=("crc",)), resume=False))
    return dict(out=out, ranked=ranked, foreign=foreign, mitigated=mitigated, tmp=tmp)


def _run(d, db, *extra):
    return main([str(a) for a in ("inject", "run", d["out"], "--db", db, "-n", "1", "--frames", "1",
                                  "--storages", "FMAP", "--json", *extra)])


def _one_line_error(rc, capsys, pattern):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("lsc: error: "), err
    assert re.search(pattern, lines[0]), lines[0]


def test_ranking_from_a_database_and_from_criticality(dirs, capsys, tmp_path):
    want = M.measured_ranking(dirs["ranked"], sha256_of(dirs["out"]))
    assert want
    assert _run(dirs, tmp_path / "a.db", "--mitigations", "tmr", "--tmr-ranking", dirs["ranked"]) == 0
    capsys.readouterr()
    cfg = json.loads(_meta(tmp_path / "a.db")["config"])
    assert cfg["tmr_ranking"] == list(want) and cfg["tmr_source"] == "campaign"
    assert _run(dirs, tmp_path / "b.db", "--mitigations", "tmr", "--tmr-ranking", "criticality") == 0
    capsys.readouterr()
    cfg = json.loads(_meta(tmp_path / "b.db")["config"])
    assert cfg["tmr_ranking"] == list(M.criticality_ranking(dirs["out"])) and cfg["tmr_source"] == "criticality"


def _meta(db):
    import sqlite3

    con = sqlite3.connect(db)
    try:
        return dict(con.execute("SELECT key, value FROM meta").fetchall())
    finally:
        con.close()


@pytest.mark.parametrize("which, pattern", [
    ("missing", r"not found"), ("garbage", r"is not an lsc inject campaign database"),
    ("foreign", r"campaign of another binary \(sha256"), ("mitigated", r"mitigated campaign"),
    ("no_tmr", r"--tmr-ranking needs --mitigations tmr")])
def test_bad_ranking_database_exits_2(dirs, capsys, tmp_path, which, pattern):
    src = {"missing": tmp_path / "nope.db", "foreign": dirs["foreign"], "mitigated": dirs["mitigated"],
           "no_tmr": dirs["ranked"]}.get(which, tmp_path / "garbage.db")
    (tmp_path / "garbage.db").write_text("not sqlite")
    mit = "crc" if which == "no_tmr" else "tmr"
    db = tmp_path / "c.db"
    _one_line_error(_run(dirs, db, "--mitigations", mit, "--tmr-ranking", src), capsys, pattern)
    assert not db.exists()


def test_prepare_resolves_the_default_ranking_and_resumes_an_older_database(dirs, tmp_path):
    import shutil
    import sqlite3

    out = dirs["out"]
    shutil.copy(dirs["ranked"], out / M.RANKING_DB)
    try:
        cfg = Config(n=1, frames=1, storages=("FMAP",), mitigations=("tmr",))
        p = prepare(out, tmp_path / "t.db", cfg, resume=False)
        assert p.config.tmr_ranking == M.measured_ranking(dirs["ranked"]) and p.config.tmr_source == "campaign"
    finally:
        (out / M.RANKING_DB).unlink()
    db = tmp_path / "old.db"                   # a database written before the tmr settings existed
    cfg = Config(n=2, frames=1, storages=("FMAP",))
    run(prepare(out, db, cfg, resume=False))
    con = sqlite3.connect(db)
    meta = json.loads(con.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()[0])
    for k in ("tmr_ranking", "tmr_source"):
        meta.pop(k)
    con.execute("UPDATE meta SET value = ? WHERE key = 'config'", (json.dumps(meta, sort_keys=True),))
    con.commit()
    con.close()
    assert prepare(out, db, cfg, resume=True).todo == []
