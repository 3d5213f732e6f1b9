"""Each example's README commands run (the quick variants; heavy ones are benchmarks)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_demo_quick(tmp_path):
    out = tmp_path / "quick.lsc"
    proc = subprocess.run([sys.executable, "examples/demo/run_demo.py", "--out", str(out),
                           "--calib-pool", "6", "--calib-size", "3"], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "DPU subgraph" in proc.stdout and "LSB" in proc.stdout
    assert (out / "model.xmodel").is_file()

