"""``event3r-stream run INPUT --out DIR``: offline reconstruction of a recording (no window dropped)."""

from __future__ import annotations

import argparse

from ..io import open_recording
from ..io.imu_options import add_imu_arguments, apply_imu_options
from ..io.rosbag import add_topic_arguments, topic_options
from ._pipeline import add_pipeline_arguments, pipeline_config, run_recording

HELP = "reconstruct a recording: trajectory.tum, keyframes.h5, map.ply, summary.json in --out"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="event recording (any supported format; see docs/formats.md)")
    p.add_argument("--format", help="read INPUT as this format instead of detecting it")
    p.add_argument("--start", type=float, metavar="S", help="first second to process (input time base)")
    p.add_argument("--end", type=float, metavar="S", help="last second to process (input time base)")
    p.add_argument("--realtime", action="store_true", help="replay at real-time speed instead of as fast as possible")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="with --realtime: replay X times real time")
    add_topic_arguments(p)
    add_imu_arguments(p)
    add_pipeline_arguments(p)


def run(args: argparse.Namespace) -> int:
    cfg = pipeline_config(args)
    with open_recording(args.input, args.format, **topic_options(args)) as rec:
        apply_imu_options(rec, args)
        run_recording(args, cfg, rec, args.start, args.end, args.speed if args.realtime else None)
    return 0
