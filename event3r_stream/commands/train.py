"""``event3r-stream train --stage pretrain|finetune --data DIR --out RUN_DIR``.

Stage 1 (``pretrain``): Masked Bin Modeling of the temporal encoder on unlabeled windows. Stage 2
(``finetune``): DUSt3R's 3D regression with MBM as an auxiliary loss, usually ``--init`` from
stage 1's ``model.pt`` or from ``import-dust3r``. Runs unchanged on a GPU (device auto-selection,
bf16 autocast) and under ``torchrun --nproc_per_node=N`` (DistributedDataParallel).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from ..errors import InputError
from ..model.config import load_model_config
from ..model.event3r import Event3R
from ..training.config import STAGES, TrainConfig, load_train_config
from ..training.data import open_datasets
from ..training.trainer import LAST, Trainer, distributed_session, init_from

HELP = "train Event3R: MBM pretraining or fine-tuning on labeled pairs"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stage", choices=STAGES, required=True)
    p.add_argument("--config", help="train config name or TOML file (default: the stage's name)")
    p.add_argument("--model", help="model config name or TOML file (default: the train config's)")
    p.add_argument("--data", type=Path, required=True, help="training data folder")
    p.add_argument("--val", type=Path, help="validation data (default: a held-out part of --data)")
    p.add_argument("--data-fraction", type=float, default=1.0, metavar="F",
                   help="train on this share of the sequences (label-efficiency experiments; default 1)")
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, log.csv, curves.png)")
    p.add_argument("--steps", type=int, help="step budget (0: none)")
    p.add_argument("--minutes", type=float, help="wall-clock budget in minutes (0: none)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--workers", type=int, help="DataLoader worker processes")
    p.add_argument("--init", type=Path, help="start from these weights (stage-1 model.pt, import-dust3r output)")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--compile", action="store_true", help="torch.compile the training step")
    p.add_argument("--channels-last", action="store_true", help="channels-last convolutions")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def apply_overrides(cfg: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """The config with the command-line budgets and sizes put over it."""
    loop = {k: v for k, v in {"steps": args.steps, "minutes": args.minutes, "batch_size": args.batch_size,
                              "workers": args.workers}.items() if v is not None}
    cfg = dataclasses.replace(cfg, stage=args.stage, loop=dataclasses.replace(cfg.loop, **loop))
    if args.lr is not None:
        cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=args.lr))
    if args.model:
        cfg = dataclasses.replace(cfg, model=args.model)
    if not cfg.loop.steps and not cfg.loop.minutes:
        raise InputError("--steps/--minutes", "no budget: give a step or a time budget")
    return cfg


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = apply_overrides(load_train_config(args.config or args.stage), args)
    model = Event3R(load_model_config(cfg.model))
    if not 0 < args.data_fraction <= 1:
        raise InputError("--data-fraction", f"must be in (0, 1], got {args.data_fraction}")
    train_set, val_set = open_datasets(args.data, cfg.stage == "finetune", args.val, cfg.loop.val_fraction,
                                       args.data_fraction)
    with distributed_session(args.device) as (info, device):
        if args.init and not args.resume:
            try:
                init_from(model, args.init)
            except ValueError as exc:
                raise InputError(args.init, str(exc)) from None
        trainer = Trainer(model, cfg, train_set, val_set, args.out, device=device, dist_info=info,
                          compile=args.compile, channels_last=args.channels_last, progress=not args.no_progress)
        if args.resume:
            last = args.out / LAST
            try:
                trainer.resume(last)
            except ValueError as exc:
                raise InputError(last, str(exc)) from None
        metrics = trainer.fit()
        trainer.close()
    if info.main:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items())
        print(f"{cfg.stage}: {trainer.step} steps in {trainer.elapsed / 60:.1f} min; {shown}")
        print(f"weights: {args.out / 'model.pt'}")
    return 0
