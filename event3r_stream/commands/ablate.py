"""``event3r-stream ablate``: the paper's ablation and label-efficiency study at small scale.

Every variant gets the same wall-clock budget (``--minutes``, pretraining included) and is
evaluated by ``eval-model`` on the validation set; the constant-depth predictor on the same
frames is the baseline row. Variants:

- ``full``: MBM pretraining (``--pretrain-minutes``), then fine-tuning;
- ``no-te``: no temporal encoder (voxels straight into the spatial encoder), fine-tuning only;
- ``no-pretrain``: fine-tuning from scratch;
- ``mbm-no-contrastive`` / ``mbm-no-consistency``: pretraining without that term;
- ``labels-10``, ``labels-10-no-pretrain``: fine-tuning on 10% of the labeled sequences
  (against ``full`` and ``no-pretrain`` on 100%).

Runs go to ``OUT/<variant>``; finished runs are skipped, so the command resumes. The tables are
written to ``OUT/ablation.md`` and ``OUT/ablation.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..io.files import write_bytes_atomic

HELP = "train and evaluate the ablation variants (same budget each) and write the tables"


@dataclass(frozen=True)
class Variant:
    name: str
    pretrain: str | None  # pretraining config, or None
    model: str = "tiny"
    fraction: float = 1.0


VARIANTS = (
    Variant("full", "pretrain"),
    Variant("no-te", None, model="tiny-no-te"),
    Variant("no-pretrain", None),
    Variant("mbm-no-contrastive", "pretrain-no-contrastive"),
    Variant("mbm-no-consistency", "pretrain-no-consistency"),
    Variant("labels-10", "pretrain", fraction=0.1),
    Variant("labels-10-no-pretrain", None, fraction=0.1),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, default=Path("data"), help="folder with train/ and val/ (train-default's)")
    p.add_argument("--out", type=Path, default=Path("runs/ablation"))
    p.add_argument("--minutes", type=float, default=20.0, help="wall-clock budget of every variant")
    p.add_argument("--pretrain-minutes", type=float, default=5.0, help="the part of it spent pretraining")
    p.add_argument("--jobs", type=int, default=2, help="runs at the same time (one thread each)")
    p.add_argument("--only", nargs="+", choices=[v.name for v in VARIANTS], help="run only these variants")


def _train(argv: list[str], log: Path) -> None:
    """One ``event3r-stream train`` in a subprocess (its own threads), resumed if interrupted."""
    out = Path(argv[argv.index("--out") + 1])
    if (out / "last.pt").is_file():
        argv = argv + ["--resume"]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as fh:
        done = subprocess.run([sys.executable, "-m", "event3r_stream", *argv, "--no-progress", "--threads", "1"],
                              stdout=fh, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise InputError(log, f"training failed (exit {done.returncode}); see the log")


def run(args: argparse.Namespace) -> int:
    variants = [v for v in VARIANTS if not args.only or v.name in args.only]
    train, val = args.data / "train", args.data / "val"
    for p in (train, val):
        if not p.exists():
            raise InputError(p, "not found (make it with event3r-stream train-default or make-dataset/simulate)")
    fine_minutes = args.minutes - args.pretrain_minutes

    def stage(name: str, argv: list[str]) -> None:
        run_dir = args.out / name
        if (run_dir / "done").is_file():
            return
        _train(argv + ["--out", str(run_dir)], args.out / "logs" / f"{name}.log")
        (run_dir / "done").write_text("finished\n")

    pretrains = sorted({v.pretrain for v in variants if v.pretrain})
    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(lambda c: stage(f"pre-{c}", ["train", "--stage", "pretrain", "--config", c, "--data", str(train),
                                                   "--minutes", str(args.pretrain_minutes)]), pretrains))

        def finetune(v: Variant) -> None:
            argv = ["train", "--stage", "finetune", "--model", v.model, "--data", str(train),
                    "--data-fraction", str(v.fraction),
                    "--minutes", str(fine_minutes if v.pretrain else args.minutes)]
            if v.pretrain and not (args.out / v.name / "last.pt").is_file():
                argv += ["--init", str(args.out / f"pre-{v.pretrain}" / "model.pt")]
            stage(v.name, argv)

        list(pool.map(finetune, variants))

        def evaluate(v: Variant) -> dict:
            report = args.out / v.name / "validation"
            if not (report / "report.json").is_file():
                with open(args.out / "logs" / f"{v.name}.eval.log", "a") as fh:
                    subprocess.run([sys.executable, "-m", "event3r_stream", "eval-model", str(val), "--checkpoint",
                                    str(args.out / v.name / "model.pt"), "--out", str(report), "--no-layout-test"],
                                   stdout=fh, stderr=subprocess.STDOUT, check=True)
            return json.loads((report / "report.json").read_text())["mean"]

        results = dict(zip([v.name for v in variants], pool.map(evaluate, variants)))
    tables = write_tables(args.out, results, args)
    print(tables)
    return 0


def write_tables(out: Path, results: dict[str, dict], args: argparse.Namespace) -> str:
    """The ablation and label-efficiency tables as Markdown (also saved with the JSON)."""
    def row(name: str, r: dict) -> str:
        return (f"| {name} | {r['depth.abs_rel']:.3f} | {r['depth.delta1']:.3f} | "
                f"{r.get('relative_pose.rot_deg_median', float('nan')):.2f} | "
                f"{r.get('relative_pose.trans_dir_deg_median', float('nan')):.1f} |")

    head = ["| variant | AbsRel | delta<1.25 | rot err (deg, median) | trans dir err (deg, median) |",
            "| --- | --- | --- | --- | --- |"]
    ablation = [n for n in ("full", "no-te", "no-pretrain", "mbm-no-contrastive", "mbm-no-consistency") if n in results]
    lines = [f"Budget {args.minutes:g} min per variant ({args.pretrain_minutes:g} min of it MBM pretraining where "
             "used), evaluated on the validation set.", "", *head]
    lines += [row(n, results[n]) for n in ablation]
    any_result = next(iter(results.values()))
    lines.append(f"| constant depth (same frames) | {any_result['depth_constant.abs_rel']:.3f} | – | – | – |")
    labels = [n for n in ("full", "labels-10", "no-pretrain", "labels-10-no-pretrain") if n in results]
    if labels:
        lines += ["", "Label efficiency (share of labeled sequences used in fine-tuning):", "", *head]
        names = {"full": "100%, with MBM pretraining", "labels-10": "10%, with MBM pretraining",
                 "no-pretrain": "100%, no pretraining", "labels-10-no-pretrain": "10%, no pretraining"}
        lines += [row(names[n], results[n]) for n in labels]
    text = "\n".join(lines) + "\n"
    write_bytes_atomic(out / "ablation.md", text.encode())
    write_bytes_atomic(out / "ablation.json", (json.dumps(results, indent=2) + "\n").encode())
    return text
