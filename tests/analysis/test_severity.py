"""The severity table: shipped defaults (the paper's Table IV), overrides, bad files."""

from __future__ import annotations

from math import isclose

import pytest

from lsc.analysis import severity
from lsc.analysis.criticality import baseline, block_rows, global_c, layer_rows, load_inputs, total_exposure
from lsc.errors import LscInputError

TABLE_IV = {"dpu_kernel": (4, 4), "backbone": (3, 4), "opencv": (2, 4), "dpu_runtime": (4, 4),
            "math": (2, 4)}


def test_defaults_are_the_papers_table_iv():
    t = severity.load()
    for block, (st, dy) in TABLE_IV.items():
        assert (t.of(block, "static").value, t.of(block, "dynamic").value) == (st, dy)
        assert t.of(block, "static").source == "default"
    assert t.of("dpu_kernel.param", "static").value == 4          # inherits its parent


def _rows(out, path=None):
    sm, rec, _ = load_inputs(out)
    base = baseline(sm, rec, severity.load(path))
    total = total_exposure(base)
    return base, total, {(r.key, r.allocation): r for r in block_rows(base, total)}


def test_block_override_scales_c(tiny_out, tmp_path):
    f = tmp_path / "sev.toml"
    f.write_text('[blocks.dpu_kernel]\nstatic = 2\n[blocks."dpu_kernel.param"]\nstatic = 1\n')
    b0, t0, r0 = _rows(tiny_out)
    b1, t1, r1 = _rows(tiny_out, f)
    assert t0 == t1                                               # O does not depend on S
    for key in r0:
        o0, o1 = r0[key], r1[key]
        assert o0.occurrence == o1.occurrence
        s_new = {"dpu_kernel.param": 1}.get(key[0], 2 if key[0].startswith("dpu_kernel") else o0.severity)
        assert o1.severity == s_new
        assert isclose(o1.criticality, o1.occurrence * s_new, rel_tol=1e-12)
        assert o1.severity_source == ("file" if key[0].startswith("dpu_kernel") else "default")
    kernel = sum(r.occurrence for k, r in r0.items() if k[0].startswith("dpu_kernel."))
    param = r0[("dpu_kernel.param", "static")].occurrence
    drop = (kernel - param) * (4 - 2) + param * (4 - 1)
    assert isclose(global_c(b0, t0) - global_c(b1, t1), drop / 4, rel_tol=1e-9)


def test_layer_override(tiny_out, tmp_path):
    f = tmp_path / "sev.toml"
    f.write_text('[layers]\nconv2 = 1\n')
    b, t, _ = _rows(tiny_out, f)
    rows = {r.key: r for r in layer_rows(b, t)}
    assert rows["layer:conv2"].severity == 1
    assert isclose(rows["layer:conv2"].criticality, rows["layer:conv2"].occurrence, rel_tol=1e-12)
    assert rows["layer:conv1"].severity == 4


@pytest.mark.parametrize("text, message", [
    ("[blocks.gpu]\nstatic = 3\n", "unknown block 'gpu'"),
    ("[blocks.opencv]\nstatic = 5\n", "severity must be an integer 1-4, got 5"),
    ("[blocks.opencv]\nstatic = 0\n", "severity must be an integer 1-4, got 0"),
    ("[blocks.opencv]\nstatic = true\n", "severity must be an integer 1-4"),
    ("[blocks.opencv]\nstatic = 2.5\n", "severity must be an integer 1-4"),
    ("[blocks.opencv]\nhot = 2\n", "takes static = N"),
    ("[blocks.opencv\nstatic = 2\n", "is not valid TOML"),
    ("[colours]\nred = 1\n", "unknown table [colours]"),
    ("[mitigations.tmr]\nlayers = -1\n", "tmr.layers must be >= 0"),
    ("[mitigations.edac]\nregions = ['FLASH']\n", "regions are among"),
    ("[mitigations.rad]\nx = 1\n", "unknown mitigation table"),
])
def test_bad_severity_files(tmp_path, text, message):
    f = tmp_path / "sev.toml"
    f.write_text(text)
    with pytest.raises(LscInputError, match=message.replace("[", r"\[").replace("(", r"\(")):
        severity.load(f)


def test_unknown_layer_is_bad_input(tiny_out, tmp_path):
    f = tmp_path / "sev.toml"
    f.write_text('[layers]\nnot_a_layer = 2\n')
    with pytest.raises(LscInputError, match="'not_a_layer', which is no DPU layer"):
        _rows(tiny_out, f)


def test_missing_severity_file(tmp_path):
    with pytest.raises(LscInputError, match="cannot read severity file"):
        severity.load(tmp_path / "nope.toml")
