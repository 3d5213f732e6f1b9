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
        if (p.get("stats") or {}).get("fidelity_line"):
            line += f"\n    {p['stats']['fidelity_line']}"
        for bname, c in ((p.get("stats") or {}).get("cost") or {}).items():
            line += (f"  cost on {bname}: {c['instructions']} instructions, {c['cycles']} cycles "
                     f"({100 * c['share_of_total_cycles']:.2f}% of the total)")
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

        parts.append(format_report(report["partition"], passes=report.get("passes")))
    if "calibration" in report:
        c = report["calibration"]
        parts.append(f"calibration: {c.get('method')} selected {c.get('selected_count', c.get('size'))} of "
                     f"{c.get('pool')} ({c.get('source')})")
        line = format_shortfall(c)
        if line:
            parts.append(line)
    if "quantization" in report:
        parts.append(format_quantization(report["quantization"]))
    for name, art in report.get("artifacts", {}).items():
        parts.append(f"{name}: {', '.join(art['files'])}" + (f": {art['summary']}" if art["summary"] else ""))
    return "\n".join(parts)


def format_quantization(q: dict[str, Any]) -> str:
    err = q.get("output_error", {})
    bc = q.get("bias_correction") or {}
    eq = q.get("equalization") or {}
    line = (f"quantization: power-of-two INT8 ({q.get('fix_pos_method')}), "
            f"{q.get('quantized_tensors')} tensors, {q.get('convs')} convs")
    if err:
        line += (f"; INT8 vs FP32 mean rel-L2 {err.get('int8_vs_fp32', float('nan')):.4g}"
                 f" (before bias correction {err.get('before_bias_correction', float('nan')):.4g})")
    if err.get("measured_on") == "finalized":
        line += " on the shipped (finalized) model"
    line += f"; equalization {'applied' if eq.get('applied') else 'not applied'} ({eq.get('mode')})"
    if isinstance(bc, dict) and "layers" in bc:
        line += f"; bias correction on {len(bc['layers'])} layers"
    ex, rc = q.get("exit_positions"), q.get("reconstruction")
    if ex:
        line += f"; exit positions moved {ex['changed']} of {ex['groups']} DPU exits"
    if rc:
        line += (f"; weight rounding reconstructed in {rc.get('kept', 0)} convs "
                 f"({rc.get('seconds', 0):.0f} s)")
    if err.get("warning"):
        line += f"\nquantization: warning: {err['warning']}"
    return line


def format_shortfall(c: dict[str, Any]) -> str:
    """One line when fewer candidates passed the positivity filter than K (``calibration.
    shortfall``), else ''."""
    sf = c.get("shortfall")
    if not sf:
        return ""
    line = (f"calibration: warning: only {sf['passed_filter']} of {sf['pool']} candidates "
            f"passed the positivity filter ({sf['filter_basis']}) for K={sf['asked']}; "
            f"{sf['filled']} next-best non-uniform candidates by AVIS excess were added")
    if sf.get("selected", sf["asked"]) < sf["asked"]:
        line += (f"; only {sf['selected']} usable ({sf.get('uniform', 0)} uniform frames "
                 f"excluded)")
    return line


def format_sensitivity(report: dict[str, Any], top: int | None = None) -> str:
    """``lsc report --sensitivity``: the per-layer table, worst first."""
    from lsc.calib.sensitivity import format_table
    from lsc.errors import LscInputError

    sens = (report.get("quantization") or {}).get("sensitivity")
    if not sens:
        raise LscInputError("this compile has no sensitivity analysis: compile with "
                            "`lsc compile --sensitivity`")
    return format_table(sens, top)
