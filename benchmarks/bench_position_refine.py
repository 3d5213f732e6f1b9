"""Output-aware fix positions (``lsc compile --refine-positions``) against the default, on the
lunar val and test splits (docs/calibration.md, "Output-aware fix positions").

``bench_ab.py`` with two arms: ``default`` (``--no-refine-positions``) and ``refined``
(``--refine-positions``), built-in synthetic calibration; per split (val 50, test 100
frames, data seed 0; ``--val`` / ``--test``) each quantized.onnx is scored in ONNX Runtime
(rel-L2 against the FP32 ``optimized.onnx``, mask mAP50-95 with ``lsc eval``'s
post-processing) with a paired bootstrap (1000 resamples) of the refined − default mAP.
Prints and writes OUT/refine.json (with the refinement's report section).

    nice -n 10 .venv/bin/python benchmarks/bench_position_refine.py --out benchmarks/_work/refine
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench_ab import DEFAULT_MODEL, run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=DEFAULT_MODEL)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/_work/refine"))
    ap.add_argument("--val", type=int, default=50)
    ap.add_argument("--test", type=int, default=100)
    a = ap.parse_args()
    res = run(a.model, a.out, {"default": ["--no-refine-positions"],
                               "refined": ["--refine-positions"]}, a.val, a.test)
    rep = json.loads((a.out / "refined.lsc" / "report.json").read_text())
    pr = rep["quantization"]["position_refinement"]
    res["refinement"] = {k: v for k, v in pr.items() if k != "changes"}
    (a.out / "refine.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res["refinement"]))


if __name__ == "__main__":
    main()
