"""``event3r-stream train-default``: the one command that makes the shipped checkpoint.

Training data (``make-dataset``, fixed seed) -> the validation set -> stage 1 MBM pretraining ->
stage 2 fine-tuning from it (its checkpoint of lowest held-out AbsRel, ``best.pt``, is the result:
the small training set is memorised late in the run) -> ``eval-model`` on the validation set -> the
weights copied into ``event3r_stream/checkpoints/tiny.pt`` with a manifest entry (config, data
seed, steps, budgets, validation figures, sha256). Every step is resumable: finished steps are skipped, an
interrupted training stage continues from its ``last.pt``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..cli import main as cli_main
from ..errors import InputError
from ..model.checkpoint import load_checkpoint

HELP = "make the default checkpoint: data, MBM pretraining, fine-tuning, validation, ship (resumable)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, default=Path("data"), help="folder for train/ and val/ (default data)")
    p.add_argument("--runs", type=Path, default=Path("runs/default"), help="folder of the two training runs")
    p.add_argument("--sequences", type=int, default=328, help="training sequences to simulate (default 328)")
    p.add_argument("--seed", type=int, default=0, help="data seed (default 0)")
    p.add_argument("--upright", action="store_true",
                   help="training data with an upright camera (make-dataset --upright: the shipped model's data)")
    p.add_argument("--pretrain-minutes", type=float, default=10.0)
    p.add_argument("--finetune-minutes", type=float, default=60.0)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    p.add_argument("--no-ship", action="store_true", help="stop after validation; leave the package as it is")


def _call(argv: list[str]) -> None:
    print("$ event3r-stream " + " ".join(argv), flush=True)
    if cli_main(argv) != 0:
        raise InputError("train-default", f"step failed: event3r-stream {' '.join(argv)}")


def _stage(args: argparse.Namespace, stage: str, minutes: float, init: Path | None) -> Path:
    out = args.runs / stage
    argv = ["train", "--stage", stage, "--data", str(args.data / "train"), "--out", str(out),
            "--minutes", str(minutes), "--threads", str(args.threads), "--device", args.device]
    if (out / "last.pt").is_file():
        argv.append("--resume")
    elif init is not None:
        argv += ["--init", str(init)]
    _call(argv)
    best = out / "best.pt"  # the fine-tuning's lowest held-out AbsRel (pretraining has none)
    return best if best.is_file() else out / "model.pt"


def run(args: argparse.Namespace) -> int:
    _call(["make-dataset", "--out", str(args.data / "train"), "--sequences", str(args.sequences),
           "--seed", str(args.seed), *(["--upright"] if args.upright else [])])
    _call(["simulate", "--validation-set", str(args.data / "val")])
    pre = _stage(args, "pretrain", args.pretrain_minutes, None)
    fine = _stage(args, "finetune", args.finetune_minutes, pre)
    report = args.runs / "validation"
    _call(["eval-model", str(args.data / "val"), "--checkpoint", str(fine), "--device", args.device,
           "--out", str(report)])
    validation = json.loads((report / "report.json").read_text())["mean"]
    if not args.no_ship:
        from ..training.checkpoint import ship_checkpoint

        steps = {"pretrain": load_checkpoint(pre)["step"], "finetune": load_checkpoint(fine)["step"],
                 "finetune_run": load_checkpoint(args.runs / "finetune" / "model.pt")["step"]}
        data = {"sequences": args.sequences, "seed": args.seed, "orientation": "upright" if args.upright else "free"}
        info = {"data": data, "steps": steps,
                "minutes": {"pretrain": args.pretrain_minutes, "finetune": args.finetune_minutes},
                "validation": validation, "recipe": "event3r-stream train-default"}
        print(f"shipped {ship_checkpoint(fine, 'tiny', info=info)}")
    return 0
