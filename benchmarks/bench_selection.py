"""Calibration-image selection, measured: AVIS vs random vs k-center, with and without bias
correction and cross-layer equalization, next to AMD Quark (XINT8) and NNCF, on one model.

Every lsc row is one ``lsc.compiler.driver.compile_model`` call with the built-in synthetic
lunar calibration pool (what ``lsc compile`` does without ``--calib``): pool N, set size K,
``calib_method`` avis | random | kcenter, ``bias_correction`` on | off, ``equalization`` on |
off (not ``auto``, so each cell is what its label says). AVIS and k-center use the first
seed, random every seed of ``--seeds`` (the seed also picks the pool: pool image i of seed
S, as ``lsc compile --seed S``). Each ``quantized.onnx`` runs in ONNX Runtime on the lunar
test split (``lsc.compiler.evaluate.lunar_test_split``; post-processing and mask metrics of
``lsc eval``: ``_Scorer``, conf 0.001, IoU 0.7, max_det 100) and is compared with its own
FP32 ``optimized.onnx`` on the same images:

    rel-L2(output o) = mean over test images of ||y_int8 - y_fp32||_2 / ||y_fp32||_2
    rel-L2           = mean of rel-L2(output0) and rel-L2(output1)

``calib s`` is report.json ``stage_seconds.quantize`` (selection scoring, statistics, bias
correction, equalization, held-out check, QDQ insertion); ``excluded`` is the number of pool
frames the AVIS positivity filter rejected (``calibration.excluded``).

Peers (benchmark only; installed in a separate venv, benchmarks/peers/README.md, and run by
``benchmarks/peers/quantize_peer.py`` in a subprocess, so lsc never imports them):

- ``quark``: AMD Quark ONNX, ``XINT8_QCONFIG`` (int8 symmetric, power-of-two scales, MinMSE,
  per tensor) + ``CLEConfig()``; ``nncf``: ``nncf.quantize`` defaults (symmetric int8,
  per-channel weights, float scales, fast bias correction).
- ``quark-adaround`` / ``quark-adaquant``: Quark's fast finetune, the ``XINT8_ADAROUND_QCONFIG``
  / ``XINT8_ADAQUANT_QCONFIG`` presets + ``CLEConfig()`` (still power-of-two per tensor);
  ``--peer-ff-iters`` lowers the presets' 1000 / 3000 iterations per layer. Each peer row's
  label says whether the written model's scheme is DPU-legal (``quantize_peer.dpu_legal``).
- Both start from the FP32 **source** model as lsc imports it (opset upgraded, shapes pinned,
  no pass run; saved as ``fp32_source.onnx``), not from lsc's ``optimized.onnx``: a user hands
  a peer the exported model, and lsc's legalization passes (BN folding, activation
  canonicalization, SiLU -> HardSwish, additive attention) are part of what lsc is measured
  on. ``--peer-fp32 optimized`` gives them lsc's legalized graph instead.
- They calibrate on exactly lsc's K images: the set AVIS selected (seed = first seed) and/or
  the first random seed's set (``--peer-sets``), rebuilt from the pool by content key.
- ``quark`` / ``nncf`` leave lsc's CPU tail (the partition's fallback nodes: the box / class
  decode) in float, as lsc does; ``quark-whole`` / ``nncf-whole`` quantize whatever the tool
  picks (the preset as shipped; Quark then quantizes the decode, whose concatenated output
  mixes pixel coordinates and class probabilities under one power-of-two scale).
- rel-L2 of a peer row is against the FP32 model it started from.

A missing peer venv or a failing peer is recorded in the JSON and the table as skipped or
failed with the reason, never left out silently.

    python benchmarks/bench_selection.py --out benchmarks/_work/selection          # full
    python benchmarks/bench_selection.py --quick --out benchmarks/_work/sel-quick  # N=16 K=8

Writes ``OUT/selection.json`` and ``OUT/selection.md``. Everything except the ``seconds``
fields is deterministic (same model and flags -> same selections, quantized sha256, metrics).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from lsc.backends.ort.backend import OrtRunner  # noqa: E402
from lsc.calib.observers import ErrorMeter  # noqa: E402
from lsc.compiler.evaluate import _Scorer, lunar_test_split, parse_names  # noqa: E402
from lsc.errors import LscInputError  # noqa: E402

PEER_CHILD = ROOT / "benchmarks" / "peers" / "quantize_peer.py"
DEFAULT_PEER_PYTHON = ROOT / "benchmarks" / "_work" / "peers-venv" / "bin" / "python"
DEFAULT_MODEL = ROOT / "examples" / "models" / "yolov8n_seg_lunar_trained_320.onnx"
METHODS = ("avis", "random", "kcenter")
METHOD_LABELS = {"avis": "lsc AVIS", "random": "lsc random", "kcenter": "lsc k-center"}
PEERS = {  # name -> (tool, keep lsc's CPU tail in float, label)
    "quark": ("quark", True, "Quark XINT8 + CLE"),
    "nncf": ("nncf", True, "NNCF default PTQ"),
    "quark-whole": ("quark", False, "Quark XINT8 + CLE, whole graph"),
    "nncf-whole": ("nncf", False, "NNCF default PTQ, whole graph"),
    "quark-adaround": ("quark-adaround", True, "Quark XINT8 + AdaRound + CLE"),
    "quark-adaquant": ("quark-adaquant", True, "Quark XINT8 + AdaQuant + CLE"),
}
PEER_BC_CLE = {"quark": ("off", "on"), "nncf": ("fast", "off"), "quark-adaround": ("off", "on"),
               "quark-adaquant": ("off", "on")}
PEER_SETS = ("avis", "random")
STANDARD_DOMAINS = {"", "ai.onnx", "com.microsoft"}  # what stock ONNX Runtime runs
MAKE_PEER_VENV = "see benchmarks/peers/README.md (python3.11 -m venv benchmarks/_work/peers-venv; " \
                 "pip install -r benchmarks/peers/requirements-peers.txt)"


@dataclass(frozen=True)
class LscConfig:
    method: str
    seed: int
    bias_correction: bool
    equalization: str  # on | off

    @property
    def key(self) -> str:
        return (f"{self.method}-s{self.seed}-{'bc' if self.bias_correction else 'nobc'}"
                f"-cle{self.equalization}")


def plan(methods, seeds, bcs, cles) -> list[LscConfig]:
    """Every (method, seed, BC, CLE) cell; AVIS and k-center use only the first seed."""
    out = []
    for m in methods:
        for s in (seeds if m == "random" else seeds[:1]):
            for bc in bcs:
                for cle in cles:
                    out.append(LscConfig(m, s, bc, cle))
    return out


class Evaluator:
    """Scores models on the test split and measures output rel-L2 against FP32 references."""

    def __init__(self, input_name, out_names, images, gts):
        self.out_names = out_names
        self.scorer = _Scorer(input_name, out_names, images, gts, keep=0)
        self.outputs: dict[str, list[dict[str, np.ndarray]]] = {}  # sha256 -> per image
        self.metrics: dict[str, dict] = {}                          # sha256 -> metrics

    def reference(self, path: Path) -> str:
        """Score an FP32 model once and keep its outputs; returns the file's sha256."""
        sha = _sha(path)
        if sha not in self.outputs:
            kept: list[dict[str, np.ndarray]] = []
            art = OrtRunner.from_path(path, threads=1)

            def run(feed):
                out = art.run(feed)
                kept.append({o: np.array(out[o], dtype=np.float32) for o in self.out_names})
                return out
            self.metrics[sha] = self._timed_score(run)
            self.outputs[sha] = kept
        return sha

    def score(self, path: Path, refs: dict[str, str]) -> dict:
        """Mask metrics of ``path`` and, per reference label -> sha256 in ``refs``, the rel-L2
        of each output (``rel_l2_per_output[label]``) and their mean (``rel_l2[label]``)."""
        meters = {lab: {o: ErrorMeter() for o in self.out_names} for lab in refs}
        art = OrtRunner.from_path(path, threads=1)
        i = 0

        def run(feed):
            nonlocal i
            out = art.run(feed)
            for lab, sha in refs.items():
                for o in self.out_names:
                    meters[lab][o].update(self.outputs[sha][i][o], out[o])
            i += 1
            return out
        m = self._timed_score(run)
        m["rel_l2_per_output"] = {lab: {o: mt.value() for o, mt in ms.items()}
                                  for lab, ms in meters.items()}
        m["rel_l2"] = {lab: float(np.mean(list(v.values())))
                       for lab, v in m["rel_l2_per_output"].items()}
        return m

    def _timed_score(self, run) -> dict:
        t0 = time.perf_counter()
        metrics, _ = self.scorer.score(run)
        metrics["score_seconds"] = round(time.perf_counter() - t0, 3)
        return metrics


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_lsc(cfg: LscConfig, model: Path, pool: int, size: int, work: Path, ev: Evaluator,
            source_sha: str) -> dict:
    from lsc.compiler.config import CompileOptions
    from lsc.compiler.driver import compile_model

    out = work / cfg.key
    t0 = time.perf_counter()
    res = compile_model(CompileOptions(model=model, out_dir=out, calib_method=cfg.method,
                                       calib_pool=pool, calib_size=size, seed=cfg.seed,
                                       bias_correction=cfg.bias_correction,
                                       equalization=cfg.equalization), log=lambda _m: None)
    compile_s = time.perf_counter() - t0
    rep = res.report
    cal, q = rep["calibration"], rep["quantization"]
    opt_sha = ev.reference(out / "optimized.onnx")
    m = ev.score(out / "quantized.onnx", {"own": opt_sha, "source": source_sha})
    return {
        "kind": "lsc", **asdict(cfg), "key": cfg.key, "pool": pool, "size": size,
        "metrics": m,
        "optimized_sha256": opt_sha, "quantized_sha256": _sha(out / "quantized.onnx"),
        "selected": [{"id": s["id"], "key": s["key"]} for s in cal["selected"]],
        # random never scores the pool, so its report's 0 means "not evaluated"
        "selected_count": cal.get("selected_count"),
        "excluded": None if cfg.method == "random" else cal.get("excluded"),
        "bias_correction_applied": q["bias_correction"].get("applied"),
        "bias_correction_eval_error_per_sweep": q["bias_correction"].get("eval_error_per_sweep"),
        "equalization_applied": q["equalization"].get("applied"),
        "equalization_pairs": len(q["equalization"].get("pairs", [])),
        "held_out_int8_vs_fp32": q["output_error"]["int8_vs_fp32"],
        "tail_nodes": [f["node"] for f in rep["partition"]["fallbacks"]
                       if f.get("position") == "tail"],
        "seconds": {"calib": rep["stage_seconds"]["quantize"],
                    "selection": cal.get("selection_seconds"),
                    "compile": round(compile_s, 3), "score": m["score_seconds"]},
    }


def calib_npz(model_proto: onnx.ModelProto, pool: int, seed: int, keys: list[str], path: Path):
    """The K pool images whose content key starts with ``keys`` (report order) as an .npz."""
    from lsc.calib.sources import content_key, open_source

    src = open_source(None, model_proto, pool=pool, default_count=pool, seed=seed)
    found: dict[str, dict[str, np.ndarray]] = {}
    for _, feed in src.iter_feeds():
        ck = content_key(feed)
        for k in keys:
            if ck.startswith(k):
                found[k] = feed
    missing = [k for k in keys if k not in found]
    if missing:
        raise RuntimeError(f"selected keys not in the rebuilt pool (seed {seed}): {missing}")
    names = sorted(found[keys[0]])
    np.savez(path, **{n: np.concatenate([found[k][n] for k in keys]) for n in names})


def run_peer(name: str, set_name: str, set_row: dict, peer_python: Path, fp32: Path,
             fp32_sha: str, model_proto, pool: int, work: Path, logs: Path,
             ev: Evaluator, ff_iters: int | None = None) -> dict:
    """One peer quantization in the peer venv (child process), scored like the lsc rows.
    The child's output goes to ``logs/peer-<name>-<set>.log``."""
    tool, tail_float, label = PEERS[name]
    bc, cle = PEER_BC_CLE[tool]
    row = {"kind": "peer", "peer": name, "tool": tool, "label": label, "calib_set": set_name,
           "calib_set_from": set_row["key"], "seed": set_row["seed"], "pool": pool,
           "size": len(set_row["selected"]), "bias_correction": bc, "equalization": cle,
           "fp32_model": fp32.name, "selected": set_row["selected"]}
    if not peer_python.exists():
        return {**row, "status": "skipped", "reason": f"peer venv missing ({peer_python})",
                "detail": MAKE_PEER_VENV}
    d = work / f"peer-{name}-{set_name}"
    d.mkdir()
    calib = d / "calib.npz"
    calib_npz(model_proto, pool, set_row["seed"], [s["key"] for s in set_row["selected"]], calib)
    cmd = [str(peer_python), str(PEER_CHILD), "--peer", tool, "--model", str(fp32),
           "--calib", str(calib), "--out", str(d / "quantized.onnx"),
           "--json-out", str(d / "peer.json")]
    if ff_iters is not None and tool in ("quark-adaround", "quark-adaquant"):
        cmd += ["--ff-iters", str(ff_iters)]
        row["ff_iters"] = ff_iters
    if tail_float:
        names = {n.name for n in onnx.load(str(fp32), load_external_data=False).graph.node}
        tail = [t for t in set_row["tail_nodes"] if t in names]
        row["float_nodes"] = len(tail)
        row["float_nodes_missing"] = [t for t in set_row["tail_nodes"] if t not in names]
        (d / "exclude.json").write_text(json.dumps(tail))
        cmd += ["--exclude", str(d / "exclude.json")]
    env = {**os.environ, "NNCF_CI": "1"}  # NNCF: no telemetry
    t0 = time.perf_counter()
    logs.mkdir(exist_ok=True)
    log_path = logs / f"peer-{name}-{set_name}.log"
    with open(log_path, "w") as logf:
        # cwd: Quark writes quantized_info.csv into the working directory
        rc = subprocess.call(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env, cwd=d)
    row["seconds"] = {"process": round(time.perf_counter() - t0, 3)}
    if rc != 0 or not (d / "peer.json").exists():
        tail_log = log_path.read_text(errors="replace").strip().splitlines()[-3:]
        return {**row, "status": "failed", "reason": f"peer exited {rc}, log {log_path}",
                "detail": " | ".join(tail_log)}
    info = json.loads((d / "peer.json").read_text())
    row.update(version=info["version"], config=info["config"], ops=info["ops"],
               domains=info["domains"], dpu_legal=info.get("dpu_legal"),
               dpu_legal_reason=info.get("dpu_legal_reason"))
    row["seconds"]["calib"] = info["seconds"]
    custom = sorted(set(info["domains"]) - STANDARD_DOMAINS)
    if custom:
        return {**row, "status": "failed", "reason": f"custom op domains {custom}"}
    m = ev.score(d / "quantized.onnx", {"own": fp32_sha})
    row["seconds"]["score"] = m["score_seconds"]
    row.update(status="ok", metrics=m, quantized_sha256=_sha(d / "quantized.onnx"))
    return row


# --- summary -------------------------------------------------------------------------------

METRICS = ("map50_95", "map50", "mean_iou", "rel_l2")


def _metric(config: dict, k: str) -> float:
    m = config["metrics"]
    return m["rel_l2"]["own"] if k == "rel_l2" else m[k]


def _agg(vals):
    v = np.array(vals, dtype=np.float64)
    return float(v.mean()), (float(v.std(ddof=1)) if v.size > 1 else None)


def summarize(configs: list[dict]) -> list[dict]:
    """Table rows: lsc configs grouped over seeds (mean, sample std), peers one by one."""
    groups: dict[tuple, list[dict]] = {}
    for c in configs:
        if c["kind"] == "lsc":
            groups.setdefault((c["method"], c["bias_correction"], c["equalization"]), []).append(c)
    rows = []
    for (method, bc, cle), cs in groups.items():
        r = {"kind": "lsc", "method": METHOD_LABELS[method],
             "bias_correction": "on" if bc else "off",
             "equalization": cle, "size": cs[0]["size"], "n": len(cs),
             "seeds": [c["seed"] for c in cs], "status": "ok", "calib_set": "own"}
        for k in METRICS:
            r[k], r[k + "_std"] = _agg([_metric(c, k) for c in cs])
        r["calib_s"], r["calib_s_std"] = _agg([c["seconds"]["calib"] for c in cs])
        ex = [c["excluded"] for c in cs if c["excluded"] is not None]
        r["excluded"] = ex[0] if len(set(ex)) == 1 else ex or None
        rows.append(r)
    for c in configs:
        if c["kind"] != "peer":
            continue
        r = {"kind": "peer", "method": c["label"], "bias_correction": c["bias_correction"],
             "equalization": c["equalization"], "size": c["size"], "n": 1, "seeds": [c["seed"]],
             "status": c["status"], "reason": c.get("reason"), "detail": c.get("detail"),
             "calib_set": c["calib_set"],
             "excluded": None, "dpu_legal": c.get("dpu_legal")}
        if c["status"] == "ok":
            for k in METRICS:
                r[k], r[k + "_std"] = _metric(c, k), None
            r["calib_s"], r["calib_s_std"] = c["seconds"]["calib"], None
        rows.append(r)
    return rows


def _f(v, std=None, digits=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    s = f"{v:.{digits}f}"
    return s + (f" ± {std:.{digits}f}" if std is not None else "")


def format_table(result: dict) -> str:
    a = result["settings"]
    lines = [f"# Calibration selection: {result['model']}", "",
             f"Test split: {a['test_count']} synthetic lunar images {a['input_hw'][0]}x"
             f"{a['input_hw'][1]} (data seed {a['data_seed']}); calibration: built-in synthetic "
             f"pool N={a['pool']}, K={a['size']}; random seeds {','.join(map(str, a['seeds']))} "
             f"(mean ± sample std), AVIS / k-center seed {a['seeds'][0]}. Mask metrics in ONNX "
             f"Runtime (conf 0.001, IoU 0.7, max_det 100). rel-L2: mean of output0/output1 "
             f"relative L2 vs the FP32 model the row started from. Peers start from "
             f"{result['peer_fp32']['what']} and use lsc's K images (calib set).", "",
             "| method | calib set | BC | CLE | K | n | mask mAP50-95 | mAP50 | mean IoU | "
             "output rel-L2 | calib s | excluded |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in result["fp32"]:
        lines.append(f"| {f['label']} | – | – | – | – | 1 | {_f(f['map50_95'])} | "
                     f"{_f(f['map50'])} | {_f(f['mean_iou'])} | – | – | – |")
    for r in result["rows"]:
        legal = {True: " (DPU-legal scheme)", False: " (not DPU-legal)"}.get(r.get("dpu_legal"), "")
        head = (f"| {r['method']}{legal} | {r['calib_set']} | {r['bias_correction']} | "
                f"{r['equalization']} | {r['size']} | {r['n']} |")
        if r["status"] != "ok":
            lines.append(head + f" {r['status']}: {r['reason']} | | | | | |")
            continue
        lines.append(head + f" {_f(r['map50_95'], r['map50_95_std'])} | "
                     f"{_f(r['map50'], r['map50_std'])} | {_f(r['mean_iou'], r['mean_iou_std'])}"
                     f" | {_f(r['rel_l2'], r['rel_l2_std'], 4)} | "
                     f"{_f(r['calib_s'], r['calib_s_std'], 1)} | "
                     f"{'–' if r['excluded'] is None else r['excluded']} |")
    return "\n".join(lines) + "\n"


def _shown(path: Path) -> str:
    """``path`` relative to the repository root when it lies inside it."""
    p = path.resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(path)


def _versions(configs: list[dict]) -> dict:
    import onnxruntime

    import lsc

    v = {"lsc": lsc.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
         "numpy": np.__version__}
    for c in configs:
        if c["kind"] == "peer" and c.get("version"):
            v[c["tool"]] = c["version"]
    return v


# --- main ----------------------------------------------------------------------------------

def _names(text: str, allowed, flag: str) -> tuple[str, ...]:
    """``parse_names``, except that an empty list is allowed (``--peers ""``: none)."""
    return parse_names(text, allowed, flag) if text.strip() else ()


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "_work" / "selection")
    ap.add_argument("--pool", type=int, default=None, help="pool N (default 64; --quick 16)")
    ap.add_argument("--size", type=int, default=None, help="set size K (default 32; --quick 8)")
    ap.add_argument("--test-count", type=int, default=None, help="default 100; --quick 10")
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--seeds", default=None, help="random seeds (default 0,1,2,3,4; --quick 0,1)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--bc", default="on,off", help="bias correction cells: on,off")
    ap.add_argument("--cle", default="on,off", help="equalization cells: on,off")
    ap.add_argument("--peers", default=",".join(PEERS),
                    help="peer rows (empty: none): " + ", ".join(PEERS))
    ap.add_argument("--peer-sets", default=",".join(PEER_SETS),
                    help="which lsc K-set the peers calibrate on: avis (AVIS, first seed), "
                         "random (first random seed)")
    ap.add_argument("--peer-fp32", choices=("source", "optimized"), default="source")
    ap.add_argument("--peer-python", type=Path, default=DEFAULT_PEER_PYTHON)
    ap.add_argument("--peer-ff-iters", type=int, default=None,
                    help="quark-adaround / quark-adaquant: fast finetune iterations per layer "
                         "(default: the presets' 1000 / 3000)")
    ap.add_argument("--keep-artifacts", action="store_true",
                    help="keep every compile / peer folder under OUT/work")
    ap.add_argument("--quick", action="store_true",
                    help="development settings: N=16, K=8, 10 test images, seeds 0,1")
    a = ap.parse_args(argv)
    q = a.quick
    a.pool = (16 if q else 64) if a.pool is None else a.pool
    a.size = (8 if q else 32) if a.size is None else a.size
    a.test_count = (10 if q else 100) if a.test_count is None else a.test_count
    a.seeds = tuple(int(s) for s in (a.seeds or ("0,1" if q else "0,1,2,3,4")).split(",") if s)
    if not 1 <= a.size <= a.pool or a.test_count < 1 or not a.seeds:
        raise LscInputError("need 1 <= --size <= --pool, --test-count >= 1 and one seed at least")
    a.methods = _names(a.methods, METHODS, "--methods")
    a.bc = tuple(v == "on" for v in _names(a.bc, ("on", "off"), "--bc"))
    a.cle = _names(a.cle, ("on", "off"), "--cle")
    a.peers = _names(a.peers, tuple(PEERS), "--peers")
    a.peer_sets = _names(a.peer_sets, PEER_SETS, "--peer-sets")
    a.peer_python = a.peer_python.absolute()
    for s in a.peer_sets:
        want = "avis" if s == "avis" else "random"
        if a.peers and want not in a.methods:
            raise LscInputError(f"--peer-sets {s} needs --methods to include {want}")
    return a


def main(argv=None) -> int:
    from lsc.compiler.importer import import_model
    from lsc.ir.graph import real_inputs

    a = parse_args(argv)
    t_start = time.perf_counter()
    imported = import_model(a.model)
    ins = real_inputs(imported.model)
    if len(ins) != 1 or len(ins[0][1]) != 4 or ins[0][1][:2] != (1, 3):
        raise LscInputError(f"needs a single static 1x3xHxW input, got {ins}")
    input_name, (_, _, H, W) = ins[0][0], ins[0][1]
    outs = [o.name for o in imported.model.graph.output]
    out_names = ("output0", "output1") if {"output0", "output1"} <= set(outs) else tuple(outs[:2])
    images, gts, _, _ = lunar_test_split(a.test_count, (H, W), a.data_seed)
    ev = Evaluator(input_name, out_names, images, gts)

    a.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="work-", dir=a.out)).resolve()  # the peer runs in it
    configs: list[dict] = []
    try:
        src_path = work / "fp32_source.onnx"
        onnx.save(imported.model, str(src_path))
        src_sha = ev.reference(src_path)
        src_m = ev.metrics[src_sha]
        print(f"selection: FP32 source mAP50-95 {src_m['map50_95']:.4f} "
              f"({a.test_count} images {H}x{W})", flush=True)
        cfgs = plan(a.methods, a.seeds, a.bc, a.cle)
        for j, c in enumerate(cfgs):
            r = run_lsc(c, a.model, a.pool, a.size, work, ev, src_sha)
            configs.append(r)
            print(f"selection: [{j + 1}/{len(cfgs)}] {c.key}: mAP50-95 "
                  f"{r['metrics']['map50_95']:.4f}, rel-L2 {r['metrics']['rel_l2']['own']:.4f}, "
                  f"calib {r['seconds']['calib']:.1f} s, excluded {r['excluded']}", flush=True)
        first = configs[0]
        fp32_rows = [{"label": "FP32 source (ORT)", "sha256": src_sha, **src_m},
                     {"label": "FP32 legalized optimized.onnx (ORT)", "from": first["key"],
                      "sha256": first["optimized_sha256"],
                      **ev.metrics[first["optimized_sha256"]]}]

        # The sets the peers reuse; the selection precedes BC / CLE, so every cell of one
        # (method, seed) must have picked the same images (checked and recorded).
        sets = {}
        for s in (a.peer_sets if a.peers else ()):
            method, seed = ("avis", a.seeds[0]) if s == "avis" else ("random", a.seeds[0])
            cells = [c for c in configs if c["method"] == method and c["seed"] == seed]
            same = all(c["selected"] == cells[0]["selected"] for c in cells)
            sets[s] = {"row": cells[0], "consistent_across_cells": same}
        if a.peer_fp32 == "source":
            peer_fp32, peer_sha = src_path, src_sha
            what = "the FP32 source model as imported (no lsc pass)"
        else:
            peer_fp32 = work / first["key"] / "optimized.onnx"
            peer_sha = first["optimized_sha256"]
            what = f"lsc's optimized.onnx ({first['key']})"
        if a.peers and not a.peer_python.exists():
            print(f"selection: peers skipped: {a.peer_python} not found; {MAKE_PEER_VENV}",
                  flush=True)
        for p in a.peers:
            for s, info in sets.items():
                r = run_peer(p, s, info["row"], a.peer_python, peer_fp32, peer_sha,
                             imported.model, a.pool, work, a.out / "logs", ev, a.peer_ff_iters)
                configs.append(r)
                msg = (f"mAP50-95 {r['metrics']['map50_95']:.4f}, rel-L2 "
                       f"{r['metrics']['rel_l2']['own']:.4f}, calib {r['seconds']['calib']:.1f} s"
                       if r["status"] == "ok" else f"{r['status']}: {r['reason']}")
                print(f"selection: peer {p} on the {s} set: {msg}", flush=True)
    finally:
        if a.keep_artifacts:
            print(f"selection: artifacts kept in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)

    result = {
        "schema_version": 1, "model": _shown(a.model), "model_sha256": imported.sha256,
        "settings": {"pool": a.pool, "size": a.size, "test_count": a.test_count,
                     "data_seed": a.data_seed, "seeds": list(a.seeds), "input_hw": [H, W],
                     "methods": list(a.methods), "bc": ["on" if b else "off" for b in a.bc],
                     "cle": list(a.cle), "peers": list(a.peers), "peer_sets": list(a.peer_sets),
                     "quick": a.quick},
        "peer_fp32": {"choice": a.peer_fp32, "what": what, "sha256": peer_sha},
        "peer_sets": {s: {"from": i["row"]["key"], "seed": i["row"]["seed"],
                          "ids": [x["id"] for x in i["row"]["selected"]],
                          "consistent_across_cells": i["consistent_across_cells"]}
                      for s, i in sets.items()},
        "fp32": fp32_rows,
        "optimized_variants": len({c["optimized_sha256"] for c in configs if c["kind"] == "lsc"}),
        "versions": _versions(configs),
        "rows": summarize(configs),
        "configs": configs,
        "seconds_total": round(time.perf_counter() - t_start, 1),
    }
    (a.out / "selection.json").write_text(json.dumps(result, indent=1) + "\n")
    (a.out / "selection.md").write_text(format_table(result))
    print(format_table(result))
    print(f"selection: wrote {a.out}/selection.json and selection.md "
          f"({result['seconds_total']:.0f} s)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except LscInputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
