"""``event3r-stream eval RUN_DIR --gt FILE``: a run's outputs against ground truth, as a report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..evaluation import evaluate_run, write_report
from ..io import open_recording
from ..io.rosbag import add_topic_arguments, topic_options

HELP = "evaluate a run's outputs (ATE/RPE, keyframe depth, reconstruction) against a recording's ground truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="output folder of `event3r-stream run`")
    p.add_argument("--gt", required=True, help="the recording with ground truth (poses, depth)")
    p.add_argument("--out", type=Path, help="report folder (default RUN_DIR/eval)")
    add_topic_arguments(p)


def run(args: argparse.Namespace) -> int:
    with open_recording(args.gt, **topic_options(args)) as rec:
        result = evaluate_run(args.run_dir, rec)
    report = write_report(args.out or args.run_dir / "eval", f"Evaluation of {args.run_dir}", {"run": result})
    print(json.dumps({k: v for k, v in result.items() if k != "figures"}, indent=2))
    print(f"report: {report}")
    return 0
