"""``event3r-stream simulate``: write a simulated sequence (or the validation set) as project HDF5."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError

HELP = "simulate an event camera in a procedural scene (events, calibration, poses, depth) to HDF5"


def _sensor(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"sensor must be WIDTHxHEIGHT (e.g. 346x260), got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"sensor {w}x{h} is outside 16..4096 pixels")
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..sim.esim import PRESETS

    p.add_argument("--scene", default="demo",
                   help="catalogue name (demo, val_*), a scene kind (room, corridor, outdoor, tabletop, "
                        "clutter) or 'random' (default: demo)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the catalogue entry's)")
    p.add_argument("--duration", type=float, default=None, help="seconds of sensor time")
    p.add_argument("--sensor", type=_sensor, default=None, help="WIDTHxHEIGHT, e.g. 240x180 or 346x260")
    p.add_argument("--motion", default=None, help="handheld, orbit, forward, slider, rotation or shake")
    p.add_argument("--noise", choices=PRESETS, default=None, help="sensor model preset")
    p.add_argument("--out", type=Path, help="output .h5 file")
    p.add_argument("--validation-set", type=Path, metavar="DIR",
                   help="write every validation sequence to DIR/<name>.h5 instead")
    p.add_argument("--figure", type=Path, metavar="PNG", help="also save a picture: events, depth, trajectory")
    p.add_argument("--list", action="store_true", help="list the catalogue and exit")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--compile", action="store_true", help="torch.compile the renderer (pays off on long runs)")
    p.add_argument("--jobs", type=int, default=2, help="processes for --validation-set (default 2)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: more oversubscribes a busy machine and runs slower)")


def run(args: argparse.Namespace) -> int:
    import torch

    from ..sim import catalogue

    torch.set_num_threads(max(1, args.threads))
    if args.list:
        for name, spec in catalogue.CATALOGUE.items():
            w, h = spec.sensor
            print(f"{name:24s} {spec.scene:9s} {spec.motion:9s} {w}x{h} {spec.duration:.1f}s seed {spec.seed}")
        return 0
    if args.duration is not None and not args.duration > 0:
        raise InputError("--duration", f"must be positive, got {args.duration}")
    if args.validation_set is not None:
        return _validation_set(args)
    if args.out is None:
        raise InputError("simulate", "give --out FILE.h5 (or --validation-set DIR, or --list)")
    spec = catalogue.lookup(args.scene, args.seed, args.duration, args.sensor, args.motion, args.noise)
    from ..sim.sequence import simulate_file

    info = simulate_file(spec, args.out, args.device, compile=args.compile)
    print(f"wrote {info['path']}: {info['events']} events, {info['depth_maps']} depth maps, "
          f"{info['samples']} rendered samples")
    if args.figure is not None:
        from ..sim.figure import plot_sequence

        print(f"wrote {plot_sequence(args.out, args.figure)}")
    return 0


def _validation_set(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from ..sim.catalogue import VALIDATION

    out = args.validation_set
    out.mkdir(parents=True, exist_ok=True)
    todo = [s for s in VALIDATION if not _has_imu(out / f"{s.name}.h5")]
    print(f"{len(VALIDATION) - len(todo)} of {len(VALIDATION)} validation sequences already in {out} "
          "(files without IMU are written again)")
    jobs = [(s, out / f"{s.name}.h5", args.device, args.compile) for s in todo]
    if args.jobs <= 1 or len(jobs) <= 1:
        for job in jobs:
            _one(job)
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn")) as pool:
            for line in pool.map(_one, jobs):
                print(line)
    return 0


def _has_imu(path: Path) -> bool:
    """True for a readable project file that has an ``imu`` group (files from before IMU have none)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return "imu" in f
    except (OSError, ValueError):
        return False


def _one(job) -> str:
    import torch

    from ..sim.sequence import simulate_file

    torch.set_num_threads(1)
    spec, path, device, compile = job
    info = simulate_file(spec, path, device, compile=compile)
    return f"wrote {path}: {info['events']} events"
