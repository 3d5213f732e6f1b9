"""`make bench`: every benchmark in this folder, one after the other, with its default
arguments; each prints its own figures (benchmarks/RESULTS.md holds the latest ones)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ["bench_front_half.py", "bench_partition.py", "bench_calibration.py",
         "bench_simulator.py", "bench_postprocess.py", "bench_lunar.py"]


def main() -> int:
    failed = []
    for name in ORDER + sorted(p.name for p in HERE.glob("bench_*.py") if p.name not in ORDER):
        print(f"=== {name}", flush=True)
        if subprocess.call([sys.executable, str(HERE / name)], cwd=HERE.parent) != 0:
            failed.append(name)
    if failed:
        print("failed: " + ", ".join(failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
