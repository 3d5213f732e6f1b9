"""Human-readable summary of a compile, from report.json alone (so `lsc report` can re-print it)."""

from __future__ import annotations

from typing import Any


def format_passes(report: dict[str, Any]) -> str:
    lines = ["passes:"]
    for p in report.get("passes", []):
        line = f"  {p['name']:<28} changes {p['changes']:>5}  {p['seconds'] * 1000:8.1f} ms"
        fid = p.get("fidelity")
        if fid:
            worst = min(fid.items(), key=lambda kv: kv[1]["cosine"])
            line += (f"  min cosine {worst[1]['cosine']:.6f} ({worst[0]}), "
                     f"max rel-L2 {max(v['rel_l2'] for v in fid.values()):.4g}")
        lines.append(line)
    return "\n".join(lines)


def format_compile_summary(report: dict[str, Any]) -> str:
    parts = []
    m = report.get("model", {})
    parts.append(f"model: {m.get('path')}  sha256 {str(m.get('sha256'))[:12]}…  "
                 f"{m.get('params', 0) / 1e6:.2f} M params, {m.get('macs', 0) / 1e9:.3f} GMACs")
    parts.append(format_passes(report))
    if "partition" in report:
        from lsc.compiler.fallback_report import format_report

        parts.append(format_report(report["partition"]))
    if "calibration" in report:
        c = report["calibration"]
        parts.append(f"calibration: {c.get('method')} selected {c.get('size')} of "
                     f"{c.get('pool')} ({c.get('source')})")
    if "quantization" in report:
        from lsc.calib.report_format import format_quantization

        parts.append(format_quantization(report["quantization"]))
    dpu = report.get("backends", {}).get("dpu")
    if dpu:
        from lsc.backends.dpu.inspect import format_backend_summary

        parts.append(format_backend_summary(dpu))
    return "\n".join(parts)
