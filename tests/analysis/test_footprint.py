"""The CPU footprint: /proc/self/smaps grouped by library, and peak bytes over time."""

from __future__ import annotations

from lsc.analysis import footprint
from lsc.analysis.criticality import peak_bytes
from lsc.analysis.model import Piece, Span
from lsc.analysis.severity import Severity

SMAPS = """\
55d0c0000000-55d0c0001000 r--p 00000000 08:01 123 /usr/bin/python3.11
Size:                  4 kB
Rss:                   4 kB
7f0000000000-7f0000100000 r-xp 00000000 08:01 124 /venv/lib/python3.11/site-packages/cv2/cv2.abi3.so
Rss:                1024 kB
7f0000100000-7f0000200000 r-xp 00000000 08:01 125 /venv/site-packages/opencv_python_headless.libs/libopenblasp-r0.so
Rss:                 512 kB
7f0000200000-7f0000300000 r-xp 00000000 08:01 126 /venv/site-packages/numpy/_core/_multiarray_umath.cpython-311-x86_64-linux-gnu.so
Rss:                 256 kB
7f0000300000-7f0000400000 r-xp 00000000 08:01 127 /venv/site-packages/numpy.libs/libscipy_openblas64_.so
Rss:                 128 kB
7f0000400000-7f0000500000 r-xp 00000000 08:01 128 /venv/site-packages/onnxruntime/capi/onnxruntime_pybind11_state.so
Rss:                2048 kB
7f0000500000-7f0000600000 rw-p 00000000 00:00 0
Rss:                 100 kB
7f0000600000-7f0000700000 rw-p 00000000 00:00 0 [heap]
Rss:                  50 kB
7ffc00000000-7ffc00021000 rw-p 00000000 00:00 0 [stack]
Rss:                   8 kB
7ffc00100000-7ffc00102000 r-xp 00000000 00:00 0 [vdso]
Rss:                   4 kB
"""


def test_smaps_grouped_by_library():
    maps = footprint.read_smaps(SMAPS)
    assert len(maps) == 10
    total, libs = footprint.group_smaps(maps)
    k = 1024
    assert total == {"backbone": (4 + 8) * k, "opencv": (1024 + 512) * k, "math": (256 + 128) * k,
                     "dpu_runtime": 2048 * k, "anon": 150 * k}
    assert libs["opencv"] == {"cv2.abi3.so": 1024 * k, "libopenblasp-r0.so": 512 * k}
    assert footprint.block_of_mapping("[vdso]") is None


def test_this_process_has_a_footprint():
    total, _ = footprint.group_smaps(footprint.read_smaps())
    assert total["backbone"] > 0 and total["anon"] > 0


def _p(nbytes, span, lo=0, hi=0, aliased=False):
    return Piece("dpu_kernel.workspace", "static", "t", None, nbytes, span, Severity(4, "default"),
                 lo, hi, aliased)


def test_peak_bytes_reuses_storage_over_time():
    pieces = [_p(100, Span.FRAME), _p(10, Span.DPU, 0, 3), _p(20, Span.DPU, 4, 9),
              _p(5, Span.DPU, 3, 4), _p(999, Span.DPU_AFTER, 3, 9, aliased=True)]
    assert peak_bytes(pieces) == 100 + 25           # steps 4: 20 + 5 live at once


def test_workspace_peak_fits_the_plan(tiny_out):
    import json

    from lsc.analysis import severity
    from lsc.analysis.criticality import baseline, load_inputs

    sm, rec, _ = load_inputs(tiny_out)
    base = baseline(sm, rec, severity.load())
    work = [p for p in base.pieces if p.block == "dpu_kernel.workspace"]
    dpu = json.loads((tiny_out / "report.json").read_text())["backends"]["dpu"]
    assert max(p.nbytes for p in work) <= peak_bytes(work) <= dpu["memory"]["peak_workspace_bytes"]
