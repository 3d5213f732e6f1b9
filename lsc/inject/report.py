"""Tables and figures of a campaign database (``lsc inject report``; docs/faults.md).

Rates are among live upsets (the faults the campaign sampled) with Wilson intervals; a
storage's rate under the uniform occurrence model multiplies it by the storage's live share of
its exposure (the dead part is masked); the whole-machine figure weights every storage by its
exposure. ``vulnerable`` is rate × live exposure in bit·s: the expected events per frame are
λ × vulnerable for an upset rate λ per bit per second.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lsc.analysis.criticality import REGION_BLOCK
from lsc.analysis.severity import MeasuredOutcome, MeasuredSeverity
from lsc.errors import LscInputError
from lsc.inject import db as campaign_db
from lsc.inject.faults import SHARED, FaultModel
from lsc.inject.host import HOST_STORAGES, HostStorage
from lsc.inject.outcome import OUTCOMES, Outcome
from lsc.inject.stats import Rate, wilson

BAD = (Outcome.CRITICAL.value, Outcome.DUE.value)


@dataclass(frozen=True)
class Group:
    """Counts of one group of faults (a stratum, a storage, a layer, a storage × bit cell)."""

    key: str
    counts: dict[str, int]

    @property
    def n(self) -> int:
        return sum(self.counts.values())

    def rate(self, outcome: str, confidence: float) -> Rate:
        return wilson(self.counts.get(outcome, 0), self.n, confidence)


def _groups(con, column: str) -> list[Group]:
    out: dict[str, dict[str, int]] = {}
    for key, outcome, k in con.execute(f"SELECT {column}, outcome, COUNT(*) FROM faults GROUP BY 1, 2"):
        out.setdefault(str(key), {})[outcome] = k
    return [Group(k, v) for k, v in sorted(out.items())]


def _rate_json(r: Rate) -> dict:
    return {"k": r.k, "n": r.n, "p": r.p, "lo": r.lo, "hi": r.hi, "rule_of_three": r.rule_of_three}


@dataclass(frozen=True)
class _Tables:
    """What a report reads from a campaign database."""

    meta: dict
    strata: tuple[tuple, ...]          # (id, key, storage, layer, bit, live_exposure, population, n)
    storages: tuple[tuple, ...]        # (name, bytes, live_exposure, total_exposure)
    by_stratum: dict[str, Group]
    by_storage: dict[str, Group]
    layers: tuple[Group, ...]
    cells: tuple[Group, ...]           # "storage:bit"
    critical: tuple[tuple, ...]        # (layer, stratum, count) of critical SDCs
    done: int
    reasons: tuple[tuple, ...]         # (outcome, reason, count)
    host_layers: frozenset = frozenset()   # "layer" keys of host faults (host buffer names)

    @property
    def confidence(self) -> float:
        return float(self.meta["config"]["confidence"])


def _load(db_path: Path) -> _Tables:
    con = campaign_db.connect(db_path)
    try:
        return _Tables(
            campaign_db.meta(con),
            tuple(con.execute("SELECT id, key, storage, layer, bit, live_exposure, population, n FROM strata "
                              "ORDER BY id")),
            tuple(con.execute("SELECT name, bytes, live_exposure, total_exposure FROM storages ORDER BY name")),
            {g.key: g for g in _groups(con, "stratum")}, {g.key: g for g in _groups(con, "storage")},
            tuple(_groups(con, "layer")), tuple(_groups(con, "storage || ':' || bit")),
            tuple(con.execute("SELECT layer, stratum, COUNT(*) FROM faults WHERE outcome = ? GROUP BY 1, 2",
                              (Outcome.CRITICAL.value,))),
            con.execute("SELECT COUNT(*) FROM faults").fetchone()[0],
            tuple(con.execute("SELECT outcome, reason, COUNT(*) FROM faults GROUP BY 1, 2 ORDER BY 1, 3 DESC")),
            campaign_db.host_layers(con))
    finally:
        con.close()


def _stratum_rows(t: _Tables) -> list[dict]:
    rows = []
    for sid, key, storage, layer, bit, live, pop, n in t.strata:
        g = t.by_stratum.get(str(sid), Group(key, {}))
        rows.append({"stratum": key, "storage": storage, "layer": layer, "bit": bit, "planned": n, "done": g.n,
                     "population": pop, "live_exposure_bit_s": live,
                     "rates": {o.value: _rate_json(g.rate(o.value, t.confidence)) for o in OUTCOMES}})
    return rows


def _storage_rows(t: _Tables) -> tuple[list[dict], dict]:
    """Per storage: rates among live upsets, under the uniform model, vulnerable exposure;
    and the whole machine (exposure-weighted, [point, lo, hi])."""
    rows, total = [], sum(r[3] for r in t.storages)
    whole = {o.value: [0.0, 0.0, 0.0] for o in OUTCOMES}
    for name, nbytes, live, tot in t.storages:
        g = t.by_storage.get(name, Group(name, {}))
        share = live / tot if tot else 0.0
        row = {"storage": name, "bytes": nbytes, "done": g.n, "live_exposure_bit_s": live,
               "total_exposure_bit_s": tot, "live_share": share, "rates": {}, "uniform_rates": {},
               "vulnerable_bit_s": {}}
        for o in OUTCOMES:
            r = g.rate(o.value, t.confidence)
            row["rates"][o.value] = _rate_json(r)
            row["uniform_rates"][o.value] = [v * share for v in (r.p, r.lo, r.hi)]
            row["vulnerable_bit_s"][o.value] = [v * live for v in (r.p, r.lo, r.hi)]
            whole[o.value] = [w + v * live for w, v in zip(whole[o.value], (r.p, r.lo, r.hi))]
        rows.append(row)
    crit = whole[Outcome.CRITICAL.value][0]
    for row in rows:
        row["critical_share"] = row["vulnerable_bit_s"][Outcome.CRITICAL.value][0] / crit if crit else 0.0
    return rows, {"total_exposure_bit_s": total, "vulnerable_bit_s": whole,
                  "uniform_rates": {o: [v / total if total else 0.0 for v in vals] for o, vals in whole.items()}}


def _layer_rows(t: _Tables) -> list[dict]:
    """Per layer: critical SDC or DUE among its live upsets, and its critical-SDC exposure
    (each critical fault standing for its stratum's live exposure over the faults done there)."""
    weight = {str(r[0]): r[5] / max(t.by_stratum[str(r[0])].n, 1) for r in t.strata if str(r[0]) in t.by_stratum}
    crit: dict[str, float] = {}
    for layer, sid, k in t.critical:
        crit[layer] = crit.get(layer, 0.0) + k * weight.get(str(sid), 0.0)
    return [{"layer": g.key, "done": g.n, "counts": g.counts,
             "critical_or_due": _rate_json(wilson(sum(g.counts.get(b, 0) for b in BAD), g.n, t.confidence)),
             "critical_bit_s": crit.get(g.key, 0.0), "host": g.key in t.host_layers} for g in t.layers]


def summarize(db_path: Path) -> dict:
    t = _load(db_path)
    storages, whole = _storage_rows(t)
    heat: dict[str, dict[int, dict]] = {}
    for g in t.cells:
        s, _, b = g.key.partition(":")
        heat.setdefault(s, {})[int(b)] = _rate_json(g.rate(Outcome.CRITICAL.value, t.confidence))
    m = t.meta
    return {"database": str(db_path), "sha256": m["sha256"], "artifact": m.get("artifact"), "config": m["config"],
            "frame_seconds": m["frame_seconds"], "planned": m["faults"], "done": t.done,
            "confidence": t.confidence, "strata": _stratum_rows(t), "storages": storages, "whole_machine": whole,
            "layers": _layer_rows(t), "storage_bit_critical": heat,
            "reasons": [{"outcome": o, "reason": r, "count": k} for o, r, k in t.reasons]}


def _ranks(values: list[float]) -> list[float]:
    """Ranks 1..n, ties averaged."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    ranks = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def spearman(a: list[float], b: list[float]) -> float | None:
    """Spearman's rank correlation (Pearson of the tie-averaged ranks); None below 3 pairs or
    for a constant side."""
    if len(a) < 3:
        return None
    ra, rb = _ranks(a), _ranks(b)
    ma, mb = sum(ra) / len(ra), sum(rb) / len(rb)
    cov = sum((x - ma) * (y - mb) for x, y in zip(ra, rb))
    va, vb = sum((x - ma) ** 2 for x in ra), sum((y - mb) ** 2 for y in rb)
    return cov / (va * vb) ** 0.5 if va and vb else None


def agreement(s: dict, ranking: tuple[str, ...]) -> dict:
    """How ``lsc criticality``'s layer ranking (highest first) agrees with the measured
    per-layer critical-SDC exposure: Spearman's rho over the layers both have."""
    measured = {r["layer"]: r["critical_bit_s"] for r in s["layers"]}
    common = [name for name in ranking if name in measured]
    rho = spearman([-float(ranking.index(n)) for n in common], [measured[n] for n in common])
    top = sorted(common, key=lambda n: -measured[n])[:5]
    return {"spearman_rho": rho, "layers": len(common), "criticality_top5": list(ranking[:5]),
            "measured_top5": top}


# ---------------------------------------------------------------------- text
def _pct(r: dict) -> str:
    if r["n"] == 0:
        return "—"
    if r["rule_of_three"]:
        hi = 100 * r["hi"]
        return f"0 (<{hi:.2g}%)" if hi < 100 else "0 (<100%)"
    return f"{100 * r['p']:.2f}% [{100 * r['lo']:.2f}, {100 * r['hi']:.2f}]"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    fmt = lambda r: "  ".join(str(x).ljust(w) for x, w in zip(r, widths)).rstrip()  # noqa: E731
    return [fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows]


def format_text(s: dict) -> str:
    c = s["config"]
    lines = [f"campaign {s['database']}: {s['done']} of {s['planned']} faults, binary {s['artifact']} "
             f"(sha256 {s['sha256'][:12]}…), {c['fault_model']}, strata {','.join(c['strata']) or 'uniform'}, "
             f"{c['frames']} frame(s) of {1e3 * s['frame_seconds']:.3f} ms, seed {c['seed']}; "
             f"rates among live upsets, {100 * s['confidence']:g}% Wilson intervals", ""]
    outs = [o.value for o in OUTCOMES]
    lines += _table(["storage", "done", "live share"] + outs + ["critical, uniform model", "share of critical bit·s"],
                    [[r["storage"], r["done"], f"{100 * r['live_share']:.3g}%"]
                     + [_pct(r["rates"][o]) for o in outs]
                     + [f"{r['uniform_rates']['critical_sdc'][0]:.3g}", f"{100 * r.get('critical_share', 0):.3g}%"]
                     for r in s["storages"]])
    host = [r for r in s["storages"] if r["storage"] in HOST_STORAGES and r["bytes"]]
    if host:
        per = host[0]["total_exposure_bit_s"] / (host[0]["bytes"] * FaultModel(c["fault_model"]).positions)
        lines += [f"host storages ({', '.join(r['storage'] for r in host)}): exposed over the host frame of "
                  f"{1e3 * per:.3f} ms (measured host stages + the DPU frame)"]
    w = s["whole_machine"]
    lines += ["", "whole machine (uniform over storage bits × frame time): "
              + ", ".join(f"{o} {v[0]:.3g} [{v[1]:.3g}, {v[2]:.3g}]" for o, v in w["uniform_rates"].items()
                          if o != "masked"),
              "per frame: expected events = λ × vulnerable exposure (λ: upsets per bit·s): "
              + ", ".join(f"{o} {v[0]:.3g} bit·s" for o, v in w["vulnerable_bit_s"].items() if o != "masked")]
    why = [f"{r['reason']} {r['count']}" for r in s["reasons"] if r["outcome"] == Outcome.CRITICAL.value]
    if why:
        lines += ["critical SDCs by first reason: " + ", ".join(why)]
    if len(s["strata"]) > len(s["storages"]):
        lines += ["", "strata:"] + _table(["stratum", "done/planned"] + outs,
                                          [[r["stratum"], f"{r['done']}/{r['planned']}"]
                                           + [_pct(r["rates"][o]) for o in outs] for r in s["strata"]])
    if s.get("criticality"):
        a = s["criticality"]
        rho = "n/a" if a["spearman_rho"] is None else f"{a['spearman_rho']:.3f}"
        lines += ["", f"lsc criticality vs measured per-layer critical-SDC exposure: Spearman rho {rho} "
                  f"over {a['layers']} layers; criticality top 5: {', '.join(a['criticality_top5'])}; "
                  f"measured top 5: {', '.join(a['measured_top5'])}"]
    top = sorted(s["layers"], key=lambda r: (-r["critical_or_due"]["lo"], r["layer"]))[:15]
    lines += ["", "most vulnerable layers (critical SDC or DUE among their live upsets; by lower bound):"]
    lines += _table(["layer", "done", "critical or DUE"],
                    [[r["layer"] + (" (host buffer)" if r.get("host") else ""), r["done"],
                      _pct(r["critical_or_due"])] for r in top])
    return "\n".join(lines)


# ---------------------------------------------------------------------- plots
def plot(s: dict, out: Path) -> list[Path]:
    """storage × bit heat map of the critical-SDC rate and per-layer bars; the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    heat = s["storage_bit_critical"]
    names = sorted(heat)
    grid = np.full((len(names), 8), np.nan)
    for i, n in enumerate(names):
        for b, r in heat[n].items():
            grid[i, int(b)] = 100 * r["p"]
    fig, ax = plt.subplots(figsize=(7, 0.5 * len(names) + 1.5))
    im = ax.imshow(grid, aspect="auto", cmap="magma")
    ax.set_xticks(range(8), [str(b) for b in range(8)])
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("bit (0 = LSB)")
    ax.set_title("critical SDC rate among live upsets (%)")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    files = [out / "inject_storage_bit.png"]
    fig.savefig(files[0], dpi=120)
    plt.close(fig)
    rows = sorted(s["layers"], key=lambda r: (-r["critical_or_due"]["lo"], r["layer"]))[:40]
    fig, ax = plt.subplots(figsize=(8, 0.22 * len(rows) + 1.5))
    p = [100 * r["critical_or_due"]["p"] for r in rows]
    err = [[100 * (r["critical_or_due"]["p"] - r["critical_or_due"]["lo"]) for r in rows],
           [100 * (r["critical_or_due"]["hi"] - r["critical_or_due"]["p"]) for r in rows]]
    ax.barh(range(len(rows)), p, xerr=err, color="tab:red")
    ax.set_yticks(range(len(rows)), [r["layer"][-40:] for r in rows], fontsize=6)
    ax.invert_yaxis()
    ax.set_xlabel("critical SDC or DUE among live upsets (%)")
    fig.tight_layout()
    files.append(out / "inject_layers.png")
    fig.savefig(files[1], dpi=120)
    plt.close(fig)
    return files


#: Fault-injection storages → the criticality model's blocks (the fetched instruction
#: register is the instruction stream's; the three on-chip banks are one block; the host
#: storages: ``HostStorage.block``).
STORAGE_BLOCK = dict(REGION_BLOCK, IREG=REGION_BLOCK["INSTR"], **{h.value: h.block for h in HostStorage})
#: A DPU layer takes its own measured severity only with at least this many upsets.
MIN_LAYER_UPSETS = 30


def _pooled(storages: list[dict]) -> MeasuredOutcome:
    """The outcome shares of several storages' live upsets, weighted by live exposure."""
    w = sum(st["live_exposure_bit_s"] for st in storages)
    share = {k: sum(st["live_exposure_bit_s"] * st["rates"][k]["p"] for st in storages) / w
             for k in ("critical_sdc", "due", "tolerable_sdc")}
    return MeasuredOutcome(sum(st["done"] for st in storages), share["critical_sdc"],
                           share["due"], share["tolerable_sdc"])


def measured_severity(s: dict, source: str) -> MeasuredSeverity:
    """The campaign summary ``s`` as ``lsc criticality --measured`` reads it: per block (the
    DPU's, and the host storages' dpu_runtime and postproc), the outcome shares of its
    storages' live upsets pooled by live exposure (bit·s); per DPU layer with at least
    ``MIN_LAYER_UPSETS`` upsets, that layer's shares (host buffers are no layers)."""
    if s["config"].get("mitigations"):
        raise LscInputError(f"{source} was run with mitigations in place; --measured needs an "
                            "unmitigated campaign")
    by_block: dict[str, list[dict]] = {}
    for st in s["storages"]:
        if st["storage"] in STORAGE_BLOCK and st["done"] and st["live_exposure_bit_s"] > 0:
            by_block.setdefault(STORAGE_BLOCK[st["storage"]], []).append(st)
    layers = {r["layer"]: MeasuredOutcome(r["done"], r["counts"].get("critical_sdc", 0) / r["done"],
                                          r["counts"].get("due", 0) / r["done"],
                                          r["counts"].get("tolerable_sdc", 0) / r["done"])
              for r in s["layers"] if r["layer"] != SHARED and r["done"] >= MIN_LAYER_UPSETS
              and not r.get("host")}
    return MeasuredSeverity(source, s["sha256"], {b: _pooled(v) for b, v in by_block.items()},
                            layers)
