"""The training loop: ``train(TrainConfig(...)) -> Path`` of the exported ONNX model.

Recipe (defaults; examples/train_lunar/README.md gives the reasons):

- Model: ``build_yolov8_seg(variant, nc=2, act='hardswish', attention='additive', seed,
  width, depth)`` — the DPU-ready YOLOv8-seg (HardSwish, additive attention), BN momentum
  0.03, started from the builder's seeded init.
- Data: ``train_images`` frames of the lunar 'train' split (or an on-disk YOLO-seg folder,
  ``data_dir``), augmented per epoch (``data.TrainSet``); validation on the first
  ``val_images`` frames of 'val'; the final ONNX is scored on ``test_images`` of 'test'.
- Optimizer: AdamW (β = (momentum, 0.999)) or SGD (Nesterov, momentum), three parameter
  groups: conv/linear weights with weight decay, BN weights and all biases without.
- LR: per iteration, cosine from lr0 to lr0·lrf over the run; linear warmup for the first
  max(warmup_epochs·nb, min_warmup_iters) iterations: weights from 0, biases from
  warmup_bias_lr, momentum / β1 from warmup_momentum, all to their scheduled values.
- Gradient-norm clipping at 10, EMA of the weights (``ema.ModelEMA``, decay 0.9999, tau
  2000), evaluation and export use the EMA.
- Validation every ``val_every`` epochs and after the last: mask mAP50-95 on the val split
  (``evaluate.evaluate_model``); the best EMA is kept in ``best.pt``.
- ``time_limit_min``: after each epoch, the epoch count is lowered (never below the
  epochs done + 1) so that the projected run fits the limit, and the cosine schedule is
  re-spanned; past the limit mid-epoch the run stops at the next batch. The limit counts
  this invocation's wall time only (validation and export come after it). ``resume``
  continues from ``last.pt`` at the epoch after the last one saved, with the cosine
  schedule spanning ``epochs`` of the new config. ``init_weights`` (a checkpoint of this
  loop) or ``init_onnx`` (an ``export_onnx`` file of the same layout, initializers by name;
  ``init_onnx.py``) warm-start the weights with a fresh optimizer, EMA and schedule; the
  activation is the config's, so a HardSwish-trained model can start a SiLU fine-tune.

Determinism: ``torch.manual_seed(seed)``, ``torch.use_deterministic_algorithms(True,
warn_only=True)``, ``torch.set_num_threads(threads)``; shuffling and augmentation are
seeded by (seed, epoch), so a resumed run sees the same batches as an uninterrupted one.

Outputs in ``out``: ``last.pt`` (model, EMA, optimizer, epoch, schedule, best fitness) each
epoch, ``best.pt``, ``results.csv`` and ``results.md`` (one row per epoch), ``model.onnx``
(best EMA, static 1×3×imgsz², opset 17, outputs output0/output1) and ``summary.json``
(config, best epoch, val and test metrics, ONNX size and sha256). Files are written to a
temporary name and renamed, so an interrupted run leaves no half-written file.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from lsc.errors import LscInputError
from lsc.ir.progress import OFF, Progress
from lsc.models.export import YOLO_OUTPUTS, export_onnx
from lsc.models.training.data import LunarScenes, TrainSet, YoloSegFolder, check_imgsz, collate
from lsc.models.training.ema import ModelEMA
from lsc.models.training.evaluate import evaluate_model, evaluate_onnx
from lsc.models.training.init_onnx import read_initializers, state_dict_from_initializers
from lsc.models.training.loss import SegLoss
from lsc.models.training.outputs import raw_outputs
from lsc.models.yolov8_seg import YOLOv8Seg, build_yolov8_seg

NC = 2
CSV_FIELDS = ["epoch", "iters", "lr", "box", "mask", "cls", "dfl", "loss", "epoch_s", "img_per_s",
              "val_map50_95", "val_map50", "val_mean_iou"]


@dataclass
class TrainConfig:
    out: str = "runs/lunar"
    imgsz: int = 256
    epochs: int = 35
    batch: int = 16
    train_images: int = 1600
    val_images: int = 100
    test_images: int = 100
    data_seed: int = 0
    data_dir: str | None = None
    variant: str = "n"
    width: float | None = None
    depth: float | None = None
    act: str = "hardswish"
    attention: str | None = "additive"
    optimizer: str = "adamw"
    lr0: float = 0.002
    lrf: float = 0.01
    momentum: float = 0.937
    weight_decay: float = 5e-4
    warmup_epochs: float = 1.0
    min_warmup_iters: int = 50
    warmup_bias_lr: float = 0.1
    warmup_momentum: float = 0.8
    grad_clip: float = 10.0
    ema_decay: float = 0.9999
    ema_tau: float = 2000.0
    augment: bool = True
    val_every: int = 5
    seed: int = 0
    threads: int = 2
    resume: bool = False
    time_limit_min: float | None = None
    export: bool = True
    init_weights: str | None = None
    init_onnx: str | None = None

    def check(self) -> "TrainConfig":
        check_imgsz(self.imgsz)
        for name in ("epochs", "batch", "train_images", "val_images", "val_every", "threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise LscInputError(f"{name} must be a positive integer, got {v!r}")
        if self.test_images < 0:
            raise LscInputError(f"test_images must be >= 0, got {self.test_images}")
        if self.optimizer not in ("adamw", "sgd"):
            raise LscInputError(f"optimizer must be 'adamw' or 'sgd', got {self.optimizer!r}")
        if not (self.lr0 > 0 and 0 < self.lrf <= 1):
            raise LscInputError(f"need lr0 > 0 and 0 < lrf <= 1, got {self.lr0}, {self.lrf}")
        if self.time_limit_min is not None and self.time_limit_min <= 0:
            raise LscInputError(f"time_limit_min must be > 0, got {self.time_limit_min}")
        if self.init_weights and self.init_onnx:
            raise LscInputError("give --init-weights or --init-onnx, not both")
        return self

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        names = {f.name for f in fields(TrainConfig)}
        return TrainConfig(**{k: v for k, v in d.items() if k in names})


def build_model(cfg: TrainConfig) -> YOLOv8Seg:
    return build_yolov8_seg(cfg.variant, nc=NC, act=cfg.act, attention=cfg.attention, seed=cfg.seed,
                            width=cfg.width, depth=cfg.depth, calib_size=64).train()


def param_groups(model: nn.Module) -> tuple[list, list, list]:
    """(conv/linear weights: decay, BN weights: no decay, biases: no decay)."""
    decay, bn, bias = [], [], []
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            if name == "bias":
                bias.append(p)
            elif isinstance(module, nn.modules.batchnorm._BatchNorm):
                bn.append(p)
            else:
                decay.append(p)
    return decay, bn, bias


def make_optimizer(cfg: TrainConfig, model: nn.Module) -> torch.optim.Optimizer:
    decay, bn, bias = param_groups(model)
    if cfg.optimizer == "adamw":
        opt = torch.optim.AdamW(bias, lr=cfg.lr0, betas=(cfg.momentum, 0.999), weight_decay=0.0)
    else:
        opt = torch.optim.SGD(bias, lr=cfg.lr0, momentum=cfg.momentum, nesterov=True)
    opt.add_param_group({"params": decay, "weight_decay": cfg.weight_decay})
    opt.add_param_group({"params": bn, "weight_decay": 0.0})
    for g in opt.param_groups:
        g.setdefault("weight_decay", 0.0)
    return opt


def schedule(cfg: TrainConfig, it: int, total: int, warmup: int) -> tuple[list[float], float]:
    """(lr of groups [bias, decay, bn], momentum) at iteration ``it`` of ``total``."""
    f = cfg.lrf + (1 - cfg.lrf) * 0.5 * (1 + math.cos(math.pi * min(it, total) / max(total, 1)))
    lr = cfg.lr0 * f
    if it >= warmup:
        return [lr, lr, lr], cfg.momentum
    t = it / warmup
    mom = cfg.warmup_momentum + t * (cfg.momentum - cfg.warmup_momentum)
    return [cfg.warmup_bias_lr + t * (lr - cfg.warmup_bias_lr), t * lr, t * lr], mom


def _set_schedule(opt: torch.optim.Optimizer, cfg: TrainConfig, lrs: list[float], mom: float) -> None:
    for g, lr in zip(opt.param_groups, lrs):
        g["lr"] = lr
        if cfg.optimizer == "adamw":
            g["betas"] = (mom, g["betas"][1])
        else:
            g["momentum"] = mom


def _atomic(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _save(path: Path, obj: dict) -> None:
    _atomic(path, lambda p: torch.save(obj, p))


def _write_logs(out: Path, rows: list[dict]) -> None:
    def w_csv(p: Path) -> None:
        with p.open("w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            wr.writeheader()
            wr.writerows(rows)

    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    md = ["| " + " | ".join(CSV_FIELDS) + " |", "|" + "---|" * len(CSV_FIELDS)]
    md += ["| " + " | ".join(fmt(r.get(k, "")) for k in CSV_FIELDS) + " |" for r in rows]
    _atomic(out / "results.csv", w_csv)
    _atomic(out / "results.md", lambda p: p.write_text("\n".join(md) + "\n"))


def make_sources(cfg: TrainConfig):
    """(train source, val source, test source or None) of Samples at cfg.imgsz."""
    if cfg.data_dir:
        train_src = YoloSegFolder(cfg.data_dir, "train", cfg.imgsz)
        val_src = YoloSegFolder(cfg.data_dir, "val", cfg.imgsz)
        test_src = YoloSegFolder(cfg.data_dir, "test", cfg.imgsz) if cfg.test_images else None
        return train_src, val_src, test_src
    return (LunarScenes("train", cfg.train_images, cfg.imgsz, cfg.data_seed),
            LunarScenes("val", cfg.val_images, cfg.imgsz, cfg.data_seed),
            LunarScenes("test", cfg.test_images, cfg.imgsz, cfg.data_seed, cache=False)
            if cfg.test_images else None)


def export_best(ema_model: nn.Module, path: Path, imgsz: int) -> None:
    model = copy.deepcopy(ema_model).eval()
    model.set_dynamic(False)
    export_onnx(model, path, (1, 3, imgsz, imgsz), dynamic=False, opset=17, input_names=["images"],
                output_names=YOLO_OUTPUTS)


def train(cfg: TrainConfig, log: Callable[[str], None] = print, progress: Progress = OFF) -> Path:
    """Train (or resume) per ``cfg``; returns the exported ONNX path (``best.pt`` without
    export). torch's thread count and deterministic-algorithms flag are restored after.
    ``progress``: a bar per epoch over its batches (lsc.ir.progress; off by default)."""
    cfg.check()
    threads = torch.get_num_threads()
    det, det_warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        return _train(cfg, log, progress)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(det, warn_only=det_warn)


def _load_checkpoint(path: Path, flag: str) -> dict:
    """A checkpoint dict written by this loop (``last.pt`` / ``best.pt``), or LscInputError."""
    if not path.exists():
        raise LscInputError(f"{flag}: no checkpoint {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises several types for a file that is not a checkpoint
        raise LscInputError(f"{flag}: {path} is not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict):
        raise LscInputError(f"{flag}: {path} is not a checkpoint of this training loop")
    return ck


def _train(cfg: TrainConfig, log: Callable[[str], None], progress: Progress = OFF) -> Path:
    t_start = time.perf_counter()
    out = Path(cfg.out)
    # read a warm-start checkpoint before anything is written: a bad one leaves no run folder
    init_ck = (_load_checkpoint(Path(cfg.init_weights), "--init-weights")
               if cfg.init_weights and not cfg.resume else None)
    init_arrays = read_initializers(cfg.init_onnx) if cfg.init_onnx and not cfg.resume else None
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)

    model = build_model(cfg)
    ema = ModelEMA(model, cfg.ema_decay, cfg.ema_tau)
    opt = make_optimizer(cfg, model)
    criterion = SegLoss(NC)
    train_src, val_src, test_src = make_sources(cfg)
    train_set = TrainSet(train_src, cfg.augment, cfg.seed)
    n = len(train_set)
    nb = math.ceil(n / cfg.batch)
    warmup = max(round(cfg.warmup_epochs * nb), cfg.min_warmup_iters)
    epochs, start_epoch, best, best_epoch, rows = cfg.epochs, 0, float("-inf"), -1, []

    last = out / "last.pt"
    if cfg.resume:
        ck = _load_checkpoint(last, "--resume")
        model.load_state_dict(ck["model"])
        ema.ema.load_state_dict(ck["ema"])
        ema.updates = ck["ema_updates"]
        opt.load_state_dict(ck["optimizer"])
        start_epoch = ck["epoch"] + 1
        best, best_epoch, rows = ck["best_fitness"], ck["best_epoch"], ck["rows"]
        log(f"resumed from {last}: epoch {start_epoch}/{epochs}, best val mAP50-95 {best:.4f}")
    elif init_ck is not None:
        # Warm start: weights only (the EMA of an earlier run); optimizer, schedule and EMA
        # averaging start fresh, so this run's cosine spans its own epochs.
        src = Path(cfg.init_weights)
        state = init_ck.get("ema") or init_ck.get("model")
        if state is None:
            raise LscInputError(f"--init-weights: {src} holds neither 'ema' nor 'model' weights")
        try:
            model.load_state_dict(state)
        except RuntimeError as e:
            raise LscInputError(f"--init-weights: {src} does not match this model: {str(e).splitlines()[0]}")
        ema.ema.load_state_dict(state)
        log(f"initialized weights from {src}")
    elif init_arrays is not None:
        # Warm start from an exported ONNX (its initializers by name); the activation is
        # the config's, so HardSwish-trained weights can start a SiLU fine-tune.
        state = state_dict_from_initializers(init_arrays, model, cfg.init_onnx)
        model.load_state_dict(state)
        ema.ema.load_state_dict(state)
        log(f"initialized weights from {cfg.init_onnx} (act {cfg.act})")
    log(f"train {n} images, val {len(val_src)}, {nb} batches/epoch of {cfg.batch}, imgsz {cfg.imgsz}, "
        f"{sum(p.numel() for p in model.parameters())} params")

    stopped = False
    epoch = start_epoch - 1
    for epoch in range(start_epoch, epochs):
        t_epoch = time.perf_counter()
        model.train()
        train_set.set_epoch(epoch)
        order = np.random.default_rng([cfg.seed, epoch]).permutation(n)
        sums, seen = torch.zeros(4), 0
        for bi in progress(range(nb), total=nb, desc=f"epoch {epoch + 1}/{epochs}", unit="batch"):
            it = epoch * nb + bi
            lrs, mom = schedule(cfg, it, epochs * nb, warmup)
            _set_schedule(opt, cfg, lrs, mom)
            batch = collate([train_set[int(i)] for i in order[bi * cfg.batch:(bi + 1) * cfg.batch]])
            total, items = criterion(raw_outputs(model, batch.images), batch)
            if not torch.isfinite(total):
                raise FloatingPointError(f"non-finite loss {items.tolist()} at epoch {epoch} batch {bi}")
            opt.zero_grad(set_to_none=True)
            total.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            ema.update(model)
            sums += items * len(batch.images)
            seen += len(batch.images)
            if cfg.time_limit_min and time.perf_counter() - t_start > 60 * cfg.time_limit_min:
                stopped = True
                log(f"time limit reached at epoch {epoch} batch {bi + 1}/{nb}")
                break
        dt = time.perf_counter() - t_epoch
        mean = (sums / max(seen, 1)).tolist()
        row = {"epoch": epoch, "iters": (epoch + 1) * nb, "lr": lrs[1], "box": mean[0], "mask": mean[1],
               "cls": mean[2], "dfl": mean[3], "loss": float(sum(mean)), "epoch_s": dt,
               "img_per_s": seen / dt, "val_map50_95": "", "val_map50": "", "val_mean_iou": ""}
        if not stopped and cfg.time_limit_min:
            per_epoch = (time.perf_counter() - t_start) / (epoch + 1 - start_epoch)
            fit = start_epoch + int(60 * cfg.time_limit_min // per_epoch)
            if fit < epochs:
                epochs = max(fit, epoch + 1)
                log(f"time limit: epochs lowered to {epochs} ({per_epoch:.0f} s/epoch)")
        final = stopped or epoch + 1 >= epochs
        if final or (epoch + 1) % cfg.val_every == 0:
            m = evaluate_model(ema.ema, val_src, NC)
            row.update(val_map50_95=m.map50_95, val_map50=m.map50, val_mean_iou=m.mean_iou)
            if m.map50_95 > best:
                best, best_epoch = m.map50_95, epoch
                _save(out / "best.pt", {"ema": ema.ema.state_dict(), "epoch": epoch, "val": m.as_dict(),
                                        "config": asdict(cfg)})
        rows.append(row)
        _write_logs(out, rows)
        _save(last, {"model": model.state_dict(), "ema": ema.ema.state_dict(), "ema_updates": ema.updates,
                     "optimizer": opt.state_dict(), "epoch": epoch, "best_fitness": best,
                     "best_epoch": best_epoch, "rows": rows, "config": asdict(cfg)})
        log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items() if v != ""))
        if final:
            break

    best_ck = torch.load(out / "best.pt", map_location="cpu", weights_only=False)
    ema.ema.load_state_dict(best_ck["ema"])
    summary = {"config": asdict(cfg), "epochs_run": epoch + 1, "epochs_planned": epochs,
               "stopped_by_time_limit": stopped, "best_epoch": best_epoch, "val": best_ck["val"],
               "seconds": round(time.perf_counter() - t_start, 1)}
    result = out / "best.pt"
    if cfg.export:
        onnx_path = out / "model.onnx"
        export_best(ema.ema, onnx_path, cfg.imgsz)
        data = onnx_path.read_bytes()
        summary["onnx"] = {"path": onnx_path.name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        if test_src is not None:
            summary["test"] = evaluate_onnx(onnx_path, test_src, NC).as_dict()
            log(f"test (ONNX) mask mAP50-95 {summary['test']['mask_map50_95']:.4f}")
        result = onnx_path
    _atomic(out / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n"))
    return result
