"""``event3r-stream eval-model``: the two-view model on sequences with ground truth (depth
AbsRel / delta<1.25 next to a constant-depth predictor, relative-pose errors, and the layout
test: the same pairs flipped, rotated, time-shuffled and empty), as a report and a table."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import InputError
from ..evaluation import LAYOUT_INPUTS, PairSpec, evaluate_pairs, write_report
from ..io import open_recording
from ._pipeline import load_model

HELP = "evaluate a checkpoint's two-view predictions on sequences with ground truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", nargs="+", type=Path, help="recordings with ground truth, or folders of .h5 files")
    p.add_argument("--checkpoint", default="default", help="checkpoint (default: the shipped one)")
    p.add_argument("--device", default="auto")
    p.add_argument("--out", type=Path, default=Path("out/eval-model"), help="report folder")
    p.add_argument("--gaps", default="1,2,4", help="window gaps of the evaluated pairs (default 1,2,4)")
    p.add_argument("--no-layout-test", dest="layout", action="store_false",
                   help="skip the layout test (flipped, rotated, time-shuffled and empty input on the pairs of the "
                        "first gap: 4 more predictions each)")


def sequences(paths: list[Path]) -> list[Path]:
    """The files named, with folders expanded to their ``*.h5``."""
    files = []
    for p in paths:
        files += sorted(p.glob("*.h5")) if p.is_dir() else [p]
    if not files:
        raise InputError(" ".join(map(str, paths)), "no recordings found")
    return files


def run(args: argparse.Namespace) -> int:
    predictor = load_model({"model": {"checkpoint": args.checkpoint, "device": args.device}})
    try:
        spec = PairSpec(gaps=tuple(int(g) for g in args.gaps.split(",")), layout=args.layout)
    except ValueError:
        raise InputError("--gaps", f"expected comma-separated integers, got {args.gaps!r}") from None
    results = {}
    for path in tqdm(sequences(args.data), desc="sequences", disable=None):
        with open_recording(path) as rec:
            results[path.stem] = evaluate_pairs(predictor, rec, spec)
    summary = summarize(results)
    results["mean"] = summary
    report = write_report(args.out, "Two-view evaluation", results)
    print(json.dumps(summary, indent=2))
    if args.layout:
        print("\n".join(layout_table(results)))
    print(f"report: {report}")
    return 0


def summarize(results: dict) -> dict:
    """Means over sequences of the per-sequence figures."""
    keys = [("depth", "abs_rel"), ("depth", "delta1"), ("depth_constant", "abs_rel"),
            ("relative_pose", "rot_deg_median"), ("relative_pose", "rot_deg_identity_median"),
            ("relative_pose", "trans_dir_deg_median"), ("layout", "abs_rel_constant")]
    keys += [("layout", f"{kind}_{name}") for name in LAYOUT_INPUTS for kind in ("abs_rel", "log_corr")]
    out = {"sequences": len(results)}
    for group, key in keys:
        vals = [r[group][key] for r in results.values() if group in r and key in r[group]]
        if vals:
            out[f"{group}.{key}"] = float(np.mean(vals))
    return out


def layout_table(results: dict) -> list[str]:
    """The layout test as a Markdown table, one row per sequence (and the mean row)."""
    head = ["sequence", "AbsRel", *(f"AbsRel {n}" for n in LAYOUT_INPUTS[1:]), "constant AbsRel",
            *(f"log corr {n}" for n in LAYOUT_INPUTS)]
    rows = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name, r in results.items():
        lay = r.get("layout") or {k.split(".", 1)[1]: v for k, v in r.items() if k.startswith("layout.")}
        if not lay:
            continue
        vals = [lay[f"abs_rel_{n}"] for n in LAYOUT_INPUTS] + [lay["abs_rel_constant"]]
        vals += [lay[f"log_corr_{n}"] for n in LAYOUT_INPUTS]
        rows.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    return rows
