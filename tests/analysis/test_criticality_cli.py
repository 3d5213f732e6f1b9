"""``lsc criticality`` end to end: the real CPU measurement, reproducible output, bad input."""

from __future__ import annotations

import json
import re
import shutil
import sys

import pytest

from lsc.analysis import footprint
from lsc.cli import main


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _one_line_error(argv, capsys, pattern):
    rc, _, err = _run(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("lsc: error: "), err
    assert re.search(pattern, lines[0]), lines[0]


def test_measured_once_then_byte_identical(tiny_out, tmp_path, capsys):
    """The first run measures the CPU side into OUT_DIR; every later run reuses the record, so
    JSON, CSV and figures are byte-identical; --remeasure replaces the record."""
    out = tmp_path / "out"
    shutil.copytree(tiny_out, out)
    (out / footprint.RECORD_NAME).unlink()
    rc, j1, err = _run(["criticality", out, "--json", "--csv", tmp_path / "a.csv",
                        "--plot", tmp_path / "p1"], capsys)
    assert rc == 0, err
    assert "measuring the CPU side" in err
    rec = json.loads((out / footprint.RECORD_NAME).read_text())
    assert rec["static_bytes"]["backbone"] > 0 and rec["static_bytes"]["math"] > 0
    assert rec["host_seconds"]["before_accelerator"] > 0
    assert rec["postprocess"] is None                       # not YOLO-seg outputs
    rc, j2, err = _run(["criticality", out, "--json", "--csv", tmp_path / "b.csv",
                        "--plot", tmp_path / "p2"], capsys)
    assert rc == 0 and "measuring" not in err
    assert j1 == j2
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    for name in ("criticality_blocks.png", "criticality_mitigation.png"):
        assert (tmp_path / "p1" / name).read_bytes() == (tmp_path / "p2" / name).read_bytes()
    report = json.loads(j1)
    assert report["artifact"]["sha256"] == rec["artifact_sha256"]
    static = report["mitigations"][1]
    assert static["notes"] == ["no allocating post-processor in this system: nothing to move"]
    rc, text, _ = _run(["criticality", out], capsys)
    assert rc == 0 and "Table IV analogue" in text and "Table V analogue" in text


def test_record_of_another_binary_is_remeasured(tiny_out, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    shutil.copytree(tiny_out, out)
    rec = json.loads((out / footprint.RECORD_NAME).read_text())
    stale = dict(rec, artifact_sha256="0" * 64)
    (out / footprint.RECORD_NAME).write_text(json.dumps(stale))
    calls = []
    monkeypatch.setattr(footprint, "measure", lambda d: calls.append(d) or rec)
    rc, _, err = _run(["criticality", out, "--json"], capsys)
    assert rc == 0, err
    assert calls == [out]
    assert json.loads((out / footprint.RECORD_NAME).read_text())["artifact_sha256"] == rec["artifact_sha256"]


def test_csv_worksheet(tiny_out, tmp_path, capsys):
    rc, _, err = _run(["criticality", tiny_out, "--csv", tmp_path / "w.csv"], capsys)
    assert rc == 0, err
    lines = (tmp_path / "w.csv").read_text().splitlines()
    assert lines[0] == ("level,key,allocation,failure_mode,bytes,byte_seconds,O,O_ordinal,S,"
                        "severity_source,C,CN,critical,mitigation,residual_C")
    rows = [ln.split(",")[1] for ln in lines[1:]]
    assert "dpu_kernel.param" in rows and "layer:conv1" in rows and "postproc" in rows


@pytest.mark.parametrize("make, args, pattern", [
    (lambda d: None, [], r"output directory not found"),
    (lambda d: d.mkdir(), [], r"holds no report\.json"),
])
def test_no_compiled_model(tmp_path, capsys, make, args, pattern):
    d = tmp_path / "o"
    make(d)
    _one_line_error(["criticality", d, *args], capsys, pattern)


def test_report_without_binary(tiny_out, tmp_path, capsys):
    out = tmp_path / "o"
    shutil.copytree(tiny_out, out)
    (out / "model.xmodel").unlink()
    _one_line_error(["criticality", out], capsys, r"holds no model\.xmodel")


@pytest.mark.parametrize("text, pattern", [
    ("[blocks.fpga]\nstatic = 2\n", r"unknown block 'fpga'"),
    ("[blocks.math]\nstatic = 7\n", r"severity must be an integer 1-4, got 7"),
    ("[blocks.math\n", r"is not valid TOML"),
    ("[layers]\nnope = 2\n", r"'nope', which is no DPU layer"),
])
def test_bad_severity_file(tiny_out, tmp_path, capsys, text, pattern):
    f = tmp_path / "s.toml"
    f.write_text(text)
    _one_line_error(["criticality", tiny_out, "--severity", f], capsys, pattern)


def test_bad_mitigations_and_outputs(tiny_out, tmp_path, capsys):
    _one_line_error(["criticality", tiny_out, "--mitigations", "static,lead"], capsys,
                    r"unknown mitigation 'lead'")
    _one_line_error(["criticality", tiny_out, "--csv", tmp_path / "missing" / "w.csv"], capsys,
                    r"does not exist")
    (tmp_path / "f").write_text("x")
    _one_line_error(["criticality", tiny_out, "--plot", tmp_path / "f"], capsys, r"not a directory")


def test_plot_needs_matplotlib(tiny_out, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    _one_line_error(["criticality", tiny_out, "--plot", tmp_path / "p"], capsys, r"lsc\[eval\]")
    assert not (tmp_path / "p").exists()


def test_severity_override_changes_c_in_the_report(tiny_out, tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text("[blocks.opencv]\nstatic = 4\n")
    _, a, _ = _run(["criticality", tiny_out, "--json"], capsys)
    _, b, _ = _run(["criticality", tiny_out, "--json", "--severity", f], capsys)
    ra, rb = json.loads(a), json.loads(b)
    oa = next(r for r in ra["blocks"] if r["key"] == "opencv")
    ob = next(r for r in rb["blocks"] if r["key"] == "opencv")
    assert ob["O"] == oa["O"] and ob["S"] == 4 and oa["S"] == 2
    assert ob["C"] == pytest.approx(2 * oa["C"], rel=1e-5)
    assert rb["global_C"] == pytest.approx(ra["global_C"] + oa["O"] * 2 / 4, rel=1e-5)
