"""``event3r-stream convert IN OUT.h5``: any supported recording -> the project HDF5 format."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from ..camera import Camera
from ..io import Recording, open_recording
from ..io.project_h5 import ProjectH5Writer
from ..io.recording import IndexedRecording
from ..io.imu_options import add_imu_arguments, apply_imu_options
from ..io.rosbag import add_topic_arguments, topic_options

HELP = "convert a recording to the project HDF5 format (streaming, atomic, with ground truth and IMU)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="event file or folder (any supported format)")
    p.add_argument("output", help="project HDF5 file to write (replaced atomically when done)")
    p.add_argument("--format", help="read the input as this format instead of detecting it")
    p.add_argument("--sort", action="store_true", help="accept unsorted timestamps (sorts in memory)")
    p.add_argument("--chunk", type=int, default=1 << 20, metavar="N", help="events per chunk (default 1M)")
    p.add_argument("--compression", choices=("gzip", "lzf"), help="compress the event datasets")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it shows only on a terminal anyway)")
    add_topic_arguments(p)
    add_imu_arguments(p)


def convert(rec: Recording, output: str | Path, chunk: int = 1 << 20, compression: str | None = None,
            progress: bool = True) -> Path:
    """Stream ``rec`` into a project HDF5 file; returns its path."""
    camera, guessed = rec.camera, False
    if camera is None:
        camera, guessed = Camera.default_for(*rec.sensor_size), True
    total = rec.event_count() if isinstance(rec, IndexedRecording) else None
    with ProjectH5Writer(output, camera, compression=compression, rectify_map=rec.rectify_map,
                         camera_guessed=guessed) as writer, \
            tqdm(total=total, unit="ev", unit_scale=True, disable=None if progress else True, file=sys.stderr,
                 desc="convert") as bar:
        gt = rec.groundtruth
        if gt.poses is not None and len(gt.poses):
            writer.set_poses(gt.poses)
        for chunk_events in rec.chunks(max_events=chunk):
            writer.append(chunk_events)
            bar.update(len(chunk_events))
        if "depth" in gt.kinds:
            for i, t_s in enumerate(gt.depth_t):  # type: ignore[arg-type]
                writer.add_depth(float(t_s), gt.load_depth(i))  # type: ignore[misc]
        imu = rec.imu()
        if imu is not None:  # stored with the sensor's stamps beside the offset that maps them
            bias = gt.imu_bias if gt.imu_bias is not None and len(gt.imu_bias) == len(imu) else None
            writer.set_imu(imu.shifted(-rec.imu_calibration.time_offset_us), rec.imu_calibration, bias)
    return Path(output)


def run(args: argparse.Namespace) -> int:
    with open_recording(args.input, args.format, sort=args.sort, **topic_options(args)) as rec:
        out = convert(apply_imu_options(rec, args), args.output, args.chunk, args.compression, progress=not args.quiet)
        if rec.camera is None:
            print(f"note: {args.input} carries no calibration; wrote a 60-degree pinhole placeholder "
                  "(marked calibration/@guessed)", file=sys.stderr)
    print(f"wrote {out}")
    return 0
