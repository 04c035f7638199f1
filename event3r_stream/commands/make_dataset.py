"""``event3r-stream make-dataset``: simulate random sequences into HDF5 shards of training windows."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError

HELP = "simulate random sequences into shards of training windows (voxels, depth, poses)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="dataset folder (resumes a partial one)")
    p.add_argument("--sequences", type=int, default=64, help="random sequences to simulate (default 64)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    p.add_argument("--windows", type=int, default=16, help="50 ms windows per sequence (default 16)")
    p.add_argument("--stride", type=float, default=0.1, help="seconds between window centres (default 0.1)")
    p.add_argument("--per-shard", type=int, default=4, help="sequences per shard file (default 4)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--compile", action="store_true", help="torch.compile the renderer in each worker")
    p.add_argument("--upright", action="store_true",
                   help="an upright camera and objects on the floor (the shipped model's data) instead of "
                        "a camera rolled over the whole circle and pitched up and down")


def run(args: argparse.Namespace) -> int:
    for name in ("sequences", "windows", "per_shard", "jobs"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}", f"must be at least 1, got {getattr(args, name)}")
    if not args.stride > 0:
        raise InputError("--stride", f"must be positive, got {args.stride}")
    from ..sim.shards import make_dataset

    info = make_dataset(args.out, args.sequences, args.seed, args.per_shard, args.windows, args.stride,
                        args.jobs, args.compile, upright=args.upright)
    secs = sum(s["seconds"] for s in info["shards"])
    rate = info["windows"] / secs if secs else 0.0
    print(f"{args.out}: {info['sequences']} sequences, {info['windows']} windows in {len(info['shards'])} shards "
          f"({rate:.2f} windows per second per worker)")
    return 0
