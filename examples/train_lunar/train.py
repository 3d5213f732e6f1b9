"""Train the DPU-ready YOLOv8-seg on the synthetic lunar rocks/craters and export ONNX.

    .venv/bin/python examples/train_lunar/train.py --out runs/lunar256        # the recipe
    .venv/bin/python examples/train_lunar/train.py --out runs/lunar256 --resume
    .venv/bin/python examples/train_lunar/train.py --imgsz 320 --act silu \
        --init-onnx examples/models/yolov8n_seg_lunar_trained_320.onnx --out runs/lunar320_silu

See README.md beside this file for the recipe and where the log goes. Everything is
``lsc.models.training.train.TrainConfig``; this script only maps flags onto it.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields

from lsc.errors import LscInputError
from lsc.ir.progress import Progress
from lsc.models.training.train import TrainConfig, train


def parse(argv=None) -> TrainConfig:
    d = TrainConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--imgsz", type=int, default=d.imgsz, help="square input size, multiple of 32")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--train-images", type=int, default=d.train_images, help="frames of the 'train' split")
    p.add_argument("--val-images", type=int, default=d.val_images, help="frames of the 'val' split")
    p.add_argument("--test-images", type=int, default=d.test_images, help="frames of 'test' scored on the ONNX")
    p.add_argument("--data-seed", type=int, default=d.data_seed, help="lsc.data.lunar dataset seed")
    p.add_argument("--data-dir", default=None, help="train on a write_dataset() folder instead of rendering")
    p.add_argument("--variant", default=d.variant, choices=["n", "s", "m"])
    p.add_argument("--width", type=float, default=None, help="override the variant's width multiple")
    p.add_argument("--depth", type=float, default=None, help="override the variant's depth multiple")
    p.add_argument("--act", default=d.act, choices=["hardswish", "silu", "relu"],
                   help="activation of every Conv block (the DPU-ready recipe: hardswish)")
    p.add_argument("--attention", default=d.attention, choices=["additive", "se", "none"],
                   help="attention after the neck C2f blocks ('none': no attention)")
    p.add_argument("--optimizer", default=d.optimizer, choices=["adamw", "sgd"])
    p.add_argument("--lr0", type=float, default=d.lr0)
    p.add_argument("--lrf", type=float, default=d.lrf, help="final LR = lr0 * lrf (cosine)")
    p.add_argument("--warmup-epochs", type=float, default=d.warmup_epochs)
    p.add_argument("--warmup-bias-lr", type=float, default=d.warmup_bias_lr,
                   help="biases' LR at the first iteration, falling to the schedule over the warmup")
    p.add_argument("--val-every", type=int, default=d.val_every)
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--out", default=d.out, help="run folder: checkpoints, results.csv/.md, model.onnx")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--init-weights", default=None,
                   help="start from the weights of a checkpoint (best.pt / last.pt of an earlier run)")
    p.add_argument("--init-onnx", default=None,
                   help="start from the weights of an exported ONNX of the same layout "
                        "(e.g. examples/models/yolov8n_seg_lunar_trained_320.onnx)")
    p.add_argument("--time-limit-min", type=float, default=None,
                   help="fit the run into this many minutes of training (epochs are lowered)")
    a = p.parse_args(argv)
    values = {f.name: getattr(a, f.name) for f in fields(TrainConfig) if hasattr(a, f.name)}
    values["augment"] = not a.no_augment
    values["attention"] = None if a.attention == "none" else a.attention
    return TrainConfig(**values)


def main(argv=None) -> int:
    try:
        cfg = parse(argv)
        path = train(cfg, progress=Progress.for_terminal())
    except LscInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"model: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
