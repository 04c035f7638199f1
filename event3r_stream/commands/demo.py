"""``event3r-stream demo``: the main job on built-in data, end to end.

Simulates the catalogue's short ``demo`` sequence (a room, hand-held motion, 240x180), runs the
pipeline on it with the shipped checkpoint while publishing on zenoh (loopback), writes the run's
outputs, evaluates them against the simulator's ground truth and draws the pictures: the
trajectory against ground truth and keyframe depth maps beside the true ones.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..evaluation import evaluate_run, write_report
from ..io import open_recording
from ..sim.catalogue import lookup
from ..sim.sequence import simulate_file
from ._pipeline import add_pipeline_arguments, pipeline_config, run_recording

HELP = "simulate a short built-in sequence, reconstruct it with the shipped model, report ATE and AbsRel"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, help="seconds of the demo sequence (default: the catalogue's, 2.5)")
    p.add_argument("--realtime", action="store_true", help="replay the sequence at real-time speed")
    add_pipeline_arguments(p, out_default="out/demo")


def run(args: argparse.Namespace) -> int:
    import torch

    out = Path(args.out)
    spec = lookup("demo", duration=args.duration)
    sequence = out / f"{spec.name}_{spec.duration:g}s.h5"
    if not sequence.is_file():
        torch.set_num_threads(1)  # the simulator runs fastest single-threaded here
        print(f"simulating the demo sequence ({spec.duration:g} s, {spec.sensor[0]}x{spec.sensor[1]}) -> {sequence}")
        simulate_file(spec, sequence)
    cfg = pipeline_config(args)
    run_dir = out / "run"
    args.out = run_dir
    with open_recording(sequence) as rec:
        run_recording(args, cfg, rec, speed=1.0 if args.realtime else None)
        result = evaluate_run(run_dir, rec)
    report = write_report(out / "report", "event3r-stream demo", {"demo": result})
    traj, depth = result["trajectory"], result.get("keyframe_depth", {})
    const = result.get("keyframe_depth_constant", {})
    print(f"ATE {traj['ate_rmse']:.4f} m (Sim(3)-aligned, path length {traj['path_length']:.2f} m, "
          f"RPE {traj.get('rpe_trans_rmse', float('nan')):.4f} m; a camera that never moved: "
          f"ATE {traj['ate_standing_still']:.4f} m)")
    if depth:
        print(f"keyframe depth AbsRel {depth['abs_rel']:.3f}, delta<1.25 {depth['delta1']:.3f} "
              f"(constant depth on the same frames: AbsRel {const.get('abs_rel', float('nan')):.3f})")
    print(f"pictures: {report.parent / 'demo_trajectory.png'}, {report.parent / 'demo_depth.png'}; report: {report}")
    return 0
