"""`lsc criticality --measured DB`: a campaign's measured outcomes set the DPU blocks' and
layers' severity (the mapping, the merge, and the refusals)."""

from __future__ import annotations

import hashlib
import json

import pytest

from inject_fixtures import compile_small
from lsc import api
from lsc.analysis import footprint
from lsc.analysis.severity import MeasuredOutcome
from lsc.cli import main
from lsc.inject.report import measured_severity, summarize

MiB = 1 << 20


def _record(out_dir) -> None:
    """A fixed CPU measurement (what footprint records) so the test measures nothing."""
    sha = hashlib.sha256((out_dir / "model.xmodel").read_bytes()).hexdigest()
    rec = {"version": footprint.RECORD_VERSION, "artifact": "model.xmodel", "artifact_sha256": sha,
           "measured_on": {"machine": "test", "python": "3.11", "frames": 3},
           "static_bytes": {"backbone": 40 * MiB, "opencv": 20 * MiB, "math": 10 * MiB,
                            "dpu_runtime": 30 * MiB},
           "libraries": {}, "emulation_bytes": 0,
           "host_seconds": {"before_accelerator": 0.001, "after_accelerator": 0.002},
           "postprocess": None}
    (out_dir / footprint.RECORD_NAME).write_text(json.dumps(rec, sort_keys=True))


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("inj_measured")
    out, other = compile_small(tmp, 0), compile_small(tmp, 1)
    for d in (out, other):
        _record(d)
    db = tmp / "c.db"
    api.inject(out, db=db, n=40, frames=1)
    return out, other, db


@pytest.mark.parametrize("crit, due, tol, want", [
    (0.0, 0.0, 0.0, 1), (1.0, 0.0, 0.0, 4), (0.0, 0.0, 1.0, 2), (0.0, 1.0, 0.0, 3),
    (0.5, 0.0, 0.0, 3),          # 2.5 rounds half up
    (0.0, 0.25, 0.5, 2), (0.1, 0.0, 0.3, 2)])
def test_expected_severity(crit, due, tol, want):
    assert MeasuredOutcome(100, crit, due, tol).severity == want


def test_blocks_pool_storages_by_live_exposure(campaign):
    out, _, db = campaign
    s = summarize(db)
    m = measured_severity(s, str(db))
    banks = [st for st in s["storages"] if st["storage"] in ("FMAP", "WGT", "BIAS")
             and st["done"] and st["live_exposure_bit_s"] > 0]
    w = sum(st["live_exposure_bit_s"] for st in banks)
    want = sum(st["live_exposure_bit_s"] * st["rates"]["critical_sdc"]["p"] for st in banks) / w
    assert m.blocks["dpu_kernel.banks"].critical == pytest.approx(want, rel=1e-12)
    assert set(m.blocks) <= {"dpu_kernel.instr", "dpu_kernel.param", "dpu_kernel.workspace",
                             "dpu_kernel.io", "dpu_kernel.banks", "dpu_runtime", "postproc"}   # + host storages
    assert all(o.n >= 30 for o in m.layers.values())


def test_criticality_uses_the_measured_severities(campaign):
    out, _, db = campaign
    plain = api.criticality(out).report
    meas = api.criticality(out, measured=db).report
    assert meas["severity"]["sources"][-1] == str(db)
    dpu = [b for b in meas["blocks"] if b["key"].startswith("dpu_kernel.")]
    assert dpu and all(b["severity_source"] == "measured" for b in dpu)
    host = [b for b in meas["blocks"] if not b["key"].startswith("dpu_kernel")]
    m = measured_severity(summarize(db), str(db))      # host storages measure dpu_runtime (and postproc)
    assert all(b["severity_source"] == ("measured" if b["key"] in m.blocks and b["allocation"] == "static"
                                        else "default") for b in host)
    m = measured_severity(summarize(db), str(db))
    for b in dpu:
        if b["key"] in m.blocks and not m.layers:
            assert b["S"] == m.blocks[b["key"]].severity
    assert meas["global_C"] != plain["global_C"] or all(
        m.blocks[b["key"]].severity == 4 for b in dpu if b["key"] in m.blocks)


def test_refuses_another_binarys_campaign(campaign, capsys):
    _, other, db = campaign
    rc = main(["criticality", str(other), "--measured", str(db)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "another binary" in err[0]
