"""The two figures of ``lsc criticality --plot DIR`` (matplotlib, the ``eval`` extra):

- ``criticality_blocks.png`` (the paper's Fig. 5): C per block under static and dynamic
  allocation, unmitigated;
- ``criticality_mitigation.png`` (Fig. 6): global C per cumulative mitigation stage, stacked
  by block.
"""

from __future__ import annotations

from pathlib import Path

from lsc.analysis.criticality import TOP_BLOCKS
from lsc.analysis.report import LABELS

FILES = ("criticality_blocks.png", "criticality_mitigation.png")
_META = {"Software": None}            # no version string: the same report gives the same bytes


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    from lsc.compiler.outdir import write_bytes_atomic
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, metadata=_META)
    write_bytes_atomic(path, buf.getvalue())


def plot_blocks(report: dict, path: Path) -> None:
    plt = _plt()
    rows = report["table_iv"]
    names = [LABELS[r["block"]].strip() for r in rows]
    st = [(r["static"] or {}).get("C", 0.0) for r in rows]
    dy = [(r["dynamic"] or {}).get("C", 0.0) for r in rows]
    fig, ax = plt.subplots(figsize=(8, 4))
    x = range(len(rows))
    ax.bar([i - 0.2 for i in x], st, 0.4, label="static allocation")
    ax.bar([i + 0.2 for i in x], dy, 0.4, label="dynamic allocation")
    ax.set_xticks(list(x), names, rotation=20, ha="right")
    ax.set_ylabel("C = O × S  (O: share of memory × time)")
    ax.set_title(f"Per-block criticality, unmitigated (global C {report['global_C']:.4f})")
    ax.set_ylim(0, 1.25 * max(st + dy + [1e-9]))
    ax.legend()
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_mitigation(report: dict, path: Path) -> None:
    plt = _plt()
    stages = report["mitigations"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    bottoms = [0.0] * len(stages)
    for b in TOP_BLOCKS:
        vals = [sum(r["C"] for r in s["blocks"] if r["key"] == b) / 4 for s in stages]
        if not any(vals):
            continue
        ax.bar(range(len(stages)), vals, 0.6, bottom=bottoms, label=LABELS[b].strip())
        bottoms = [u + v for u, v in zip(bottoms, vals)]
    for i, s in enumerate(stages):
        ax.text(i, bottoms[i], f"{s['global_C']:.4f}", ha="center", va="bottom")
    ax.set_xticks(range(len(stages)), [s["label"] for s in stages], rotation=12, ha="right")
    ax.set_ylabel("global C (sum of O × S / 4)")
    ax.set_ylim(0, 1.4 * max(bottoms + [1e-9]))
    ax.set_title("Cumulative criticality reduction under progressive mitigation")
    ax.legend(fontsize=8, ncol=3, loc="upper center")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_all(report: dict, out_dir: Path) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f for f in FILES]
    plot_blocks(report, paths[0])
    plot_mitigation(report, paths[1])
    return paths
