"""`lsc inject run` / `lsc inject report`: a small campaign, its report and plots, and bad
input (one line on stderr, exit 2, nothing half-written)."""

from __future__ import annotations

import json
import re
import sqlite3

import pytest

from inject_fixtures import compile_small
from lsc.cli import main


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("inj_cli")
    return compile_small(tmp, 0), compile_small(tmp, 1), tmp


def _ok(argv, capsys) -> str:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return cap.out


def _one_line_error(argv, capsys, pattern):
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("lsc: error: "), err
    assert re.search(pattern, lines[0]), lines[0]


def test_run_and_report(dirs, capsys, tmp_path):
    out, _, _ = dirs
    db = tmp_path / "c.db"
    s = json.loads(_ok(["inject", "run", out, "--db", db, "-n", "4", "--frames", "1", "--json"], capsys))
    assert s["done"] == s["planned"] == 4 * len(s["strata"])
    assert {r["storage"] for r in s["storages"]} == {"INSTR", "PARAM", "IO", "WORK", "FMAP", "WGT", "BIAS", "IREG",
                                                     "HOST_IN", "HOST_OUT"}     # no POST: no detection head
    w = s["whole_machine"]["uniform_rates"]
    assert set(w) == {"masked", "tolerable_sdc", "critical_sdc", "due"}
    text = _ok(["inject", "report", db, "--plot", tmp_path / "plots"], capsys)
    assert "whole machine" in text and "most vulnerable layers" in text
    assert (tmp_path / "plots" / "inject_storage_bit.png").stat().st_size > 0
    assert (tmp_path / "plots" / "inject_layers.png").stat().st_size > 0
    again = json.loads(_ok(["inject", "report", db, "--json"], capsys))
    assert again["storages"] == s["storages"]
    # resuming a finished campaign runs nothing and reports the same
    s2 = json.loads(_ok(["inject", "run", out, "--db", db, "-n", "4", "--frames", "1", "--json", "--resume"],
                        capsys))
    assert s2["storages"] == s["storages"]


def test_bad_input_is_one_line_and_exit_2(dirs, capsys, tmp_path):
    out, other, tmp = dirs
    empty = tmp_path / "empty"
    empty.mkdir()
    db = tmp_path / "a.db"
    _ok(["inject", "run", out, "--db", db, "-n", "2", "--frames", "1", "--storages", "WORK", "--json"], capsys)
    cases = [
        (["inject", "run", empty], r"holds no model\.xmodel|compile output"),
        (["inject", "run", tmp_path / "nope"], r"not a compile output directory|not found"),
        (["inject", "run", out, "--strata", "storage,colour"], r"unknown --strata"),
        (["inject", "run", out, "--margin", "1.5"], r"--margin must lie in \(0, 1\)"),
        (["inject", "run", out, "--margin", "0"], r"--margin must lie in \(0, 1\)"),
        (["inject", "run", out, "--fault-model", "mbu3"], r"unknown --fault-model"),
        (["inject", "run", out, "--storages", "DRAM"], r"unknown storage 'DRAM'"),
        (["inject", "run", out, "--executor", "ray", "--address", "ray://127.0.0.1:1"],
         r"cannot reach the Ray cluster at ray://127\.0\.0\.1:1"),
        (["inject", "run", out, "--executor", "ray", "--address", "nowhere"], r"--address 'nowhere'"),
        (["inject", "run", out, "--db", db, "-n", "2", "--frames", "1", "--storages", "WORK"], r"exists: pass --resume"),
        (["inject", "run", other, "--db", db, "-n", "2", "--frames", "1", "--storages", "WORK", "--resume"],
         r"campaign of another binary \(sha256"),
        (["inject", "run", out, "--db", db, "-n", "3", "--frames", "1", "--storages", "WORK", "--resume"],
         r"other settings \(n differ"),
        (["inject", "report", tmp_path / "missing.db"], r"not found"),
        (["inject", "report", out / "report.json"], r"not an lsc inject campaign database"),
    ]
    for argv, pattern in cases:
        _one_line_error(argv, capsys, pattern)
    assert not (empty / "inject.db").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.db", "empty"]     # nothing half-written
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*) FROM faults").fetchone()[0] == 2
    con.close()


def test_plot_into_a_file_is_refused_before_any_work(dirs, capsys, tmp_path):
    out, _, _ = dirs
    db = tmp_path / "p.db"
    _ok(["inject", "run", out, "--db", db, "-n", "2", "--frames", "1", "--storages", "WORK", "--json"], capsys)
    blocker = tmp_path / "plots"
    blocker.write_text("a file, not a folder")
    _one_line_error(["inject", "report", db, "--plot", blocker], capsys, r"exists and is not a directory")
    assert blocker.read_text() == "a file, not a folder"


def test_mbu2_by_layer_and_bit(dirs, capsys, tmp_path):
    out, _, _ = dirs
    s = json.loads(_ok(["inject", "run", out, "--db", tmp_path / "m.db", "-n", "1", "--frames", "1",
                        "--fault-model", "mbu2", "--strata", "layer,bit", "--json"], capsys))
    assert s["config"]["fault_model"] == "mbu2" and s["done"] == s["planned"] == len(s["strata"])
    assert {r["bit"] for r in s["strata"]} == set(range(7))            # lower bits 0..6
    con = sqlite3.connect(tmp_path / "m.db")
    assert {w for (w,) in con.execute("SELECT DISTINCT width FROM faults")} == {2}
    con.close()
