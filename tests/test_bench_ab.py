"""benchmarks/bench_ab.py, whose figures chose the quantizer's defaults (docs/calibration.md,
"Choosing the default on val"): arms are parsed like a shell line and never evaluated, the
default arms are the documented comparison, and the paired score compares like with like."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import bench_module

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ab.py"


@pytest.fixture(scope="module")
def ab():
    with bench_module("bench_ab") as mod:
        yield mod


def test_arms_are_split_like_a_shell_line_and_never_evaluated(ab):
    assert ab.parse_arm("recon=--reconstruct --reconstruct-iters 20") == (
        "recon", ["--reconstruct", "--reconstruct-iters", "20"])
    assert ab.parse_arm("plain=") == ("plain", [])
    assert ab.parse_arm("x=--pass-option 'a=__import__(\"os\")'") == (
        "x", ["--pass-option", 'a=__import__("os")'])
    for bad in ("noequals", "=--x", "two words=--x", "1st=--x"):
        with pytest.raises(SystemExit, match="NAME=FLAGS"):
            ab.parse_arm(bad)


def test_default_arms_are_the_documented_comparison(ab):
    arms = dict(ab.parse_arm(t) for t in ab.DEFAULT_ARMS)
    assert list(arms) == ["exit", "refine", "recon", "both"]
    assert arms["recon"] == ["--reconstruct"] and "--no-reconstruct" in arms["exit"]
    doc = (BENCH.parents[1] / "docs" / "calibration.md").read_text()
    assert "benchmarks/bench_ab.py" in doc and '"recon=--reconstruct"' in doc


def test_a_split_is_the_lunar_split_of_data_seed_0(ab):
    from lsc.compiler.evaluate import lunar_split, lunar_test_split

    images, gts = ab.split("test", 2, (64, 64))
    ref = lunar_test_split(2, (64, 64), 0)
    assert all((a == b).all() for a, b in zip(images, ref[0]))
    val = lunar_split("val", 2, (64, 64), 0)[0]
    assert not (val[0] == images[0]).all()
