"""What the visual-inertial initialisation needs from the visual poses.

For each recording with an IMU and ground-truth poses, ``mapping.inertial.initialise`` (the
pipeline's, default ``[frontend.inertial]``) is given poses every ``--gap`` seconds over spans
starting at 0.1 s: the ground truth shrunk to a third (a visual map's arbitrary unit), exact and
with Gaussian position noise of ``--noise`` millimetres (metric, before shrinking), and, for each
``--runs`` directory holding a run of the same recording, the run's own trajectory (its window
poses, interpolated). Printed: the recovered scale as a share of the true one (1.000 is exact;
the truth of a run is its Sim(3) alignment's scale), "-" where ``initialise`` declines (too
little excitation, gravity off, the scale's standard error over ``max_scale_error``), "n/a" where there
is no run or it never translated.

    .venv/bin/python bench/vi_init.py [--data data/val] [--demo data/demo.h5] [--runs DIR ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from event3r_stream import poses
from event3r_stream.io import open_recording
from event3r_stream.mapping.geometry import umeyama
from event3r_stream.mapping.inertial import Inertial, InertialConfig, initialise

SHRINK = 3.0  # metres per visual unit


def recovered(inertial: Inertial, times: np.ndarray, T_wc: np.ndarray, truth: float) -> str:
    """``initialise`` on poses ``T_wc`` at ``times``: its scale over ``truth``, or "-"."""
    init = initialise(inertial, list(range(len(times))), list(times), list(T_wc))
    declined = init is None or init.scale_sigma > inertial.config.max_scale_error
    return "-" if declined else f"{init.scale / truth:.3f}"


def row(path: Path, spans: list[float], gap: float, noise_mm: list[float], runs: list[Path]) -> list[str] | None:
    """One recording's cells: per span, exact truth, each noise level, each run."""
    with open_recording(path) as rec:
        raw, gt = rec.imu_raw(), rec.groundtruth.poses
        if raw is None or gt is None:
            return None
        inertial = Inertial(rec.imu_calibration, InertialConfig())
        inertial.add(raw)
    rng = np.random.default_rng(0)
    trajectories = [np.loadtxt(f) if f.exists() else None for f in (r / path.stem / "trajectory.tum" for r in runs)]
    cells = []
    for span in spans:
        t = np.arange(0.1, 0.1 + span + 1e-9, gap)
        T = poses.interpolate(gt, t)
        T[:, :3, 3] /= SHRINK
        cells.append(recovered(inertial, t, T, SHRINK))
        for mm in noise_mm:
            noisy = T.copy()
            noisy[:, :3, 3] += rng.normal(0.0, mm * 1e-3 / SHRINK, noisy[:, :3, 3].shape)
            cells.append(recovered(inertial, t, noisy, SHRINK))
        for est in trajectories:
            E = None if est is None else poses.interpolate(est, t)
            if E is None or np.ptp(E[:, :3, 3], axis=0).max() < 1e-9:  # no run, or one that never translated
                cells.append("n/a")
                continue
            truth = umeyama(E[:, :3, 3], poses.interpolate(gt, t)[:, :3, 3]).s
            cells.append(recovered(inertial, t, E, truth))
    return cells


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/val"))
    ap.add_argument("--demo", type=Path, default=Path("data/demo.h5"))
    ap.add_argument("--spans", type=float, nargs="+", default=[0.8, 1.2, 1.8], help="seconds of poses")
    ap.add_argument("--gap", type=float, default=0.1, help="seconds between poses")
    ap.add_argument("--noise", type=float, nargs="+", default=[1.0, 3.0], help="position noise (mm)")
    ap.add_argument("--runs", type=Path, nargs="*", default=[],
                    help="directories holding runs named like the recordings (R/val_office_handheld/trajectory.tum)")
    args = ap.parse_args()
    paths = sorted(args.data.glob("*.h5")) + ([args.demo] if args.demo.exists() else [])
    kinds = ["truth"] + [f"{mm:g} mm" for mm in args.noise] + [f"run {r.name}" for r in args.runs]
    header = [f"{span:g} s {k}" for span in args.spans for k in kinds]
    print("| recording | " + " | ".join(header) + " |")
    print("|---" * (len(header) + 1) + "|")
    for path in paths:
        cells = row(path, args.spans, args.gap, args.noise, args.runs)
        if cells is not None:
            print(f"| {path.stem} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
