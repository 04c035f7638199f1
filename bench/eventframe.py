"""Event-frame cost per window against the project's voxelizer on the same windows, in one run.

Real 50 ms windows of validation recordings at 346x260 (val_corridor_fast, val_hall_shake: the
lens-distorted one) and 240x180 (val_office_handheld); every kind of
:class:`~event3r_stream.eventframe.EventFrames` in its default configuration (blur, splat,
normalization included; "compensated" with the ground-truth angular velocity of the window)
against ``Voxelizer(camera, bins=5, size=(128, 96))``, the pipeline's per-window voxel grid.
Each window is timed ``--repeats`` times per method (the median kept), one thread, process CPU
time (the one-core figure on a shared machine). Budget (issue, item 1): at most 3 ms per window
at 346x260.

    .venv/bin/python bench/eventframe.py [--data data/val] [--windows N] [--repeats R]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from _timing import median_cpu_s  # noqa: E402
from event3r_stream import poses  # noqa: E402
from event3r_stream.eventframe import KINDS, EventFrames, angular_velocity  # noqa: E402
from event3r_stream.io import open_recording  # noqa: E402
from event3r_stream.voxel import Voxelizer  # noqa: E402
from event3r_stream.windowing import Windower  # noqa: E402

SEQUENCES = ("val_corridor_fast", "val_hall_shake", "val_office_handheld")
BUDGET_MS = 3.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/val"))
    ap.add_argument("--windows", type=int, default=40, help="windows per recording (from its start)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    ok = True
    for seq in SEQUENCES:
        path = args.data / f"{seq}.h5"
        if not path.exists():
            print(f"{seq}: not found in {args.data}, skipped")
            continue
        rec = open_recording(path)
        cam, gt = rec.camera, rec.groundtruth
        t0, _ = rec.time_range()
        wins = list(Windower(dt_us=50_000).windows(rec.chunks(t0, t0 + args.windows * 50_000)))
        vox = Voxelizer(cam, bins=5, size=(128, 96))
        frames = {kind: EventFrames(cam, kind=kind) for kind in KINDS}
        omegas = []
        for w in wins:
            R = poses.interpolate(gt.poses, np.array([w.t0_us, w.t_end_us]) * 1e-6)[:, :3, :3]
            omegas.append(angular_velocity(R[0], R[1], w.dt_us * 1e-6))
        w0 = wins[0]
        vox(w0.events, w0.t0_us, w0.dt_us)  # compile or load the kernels, allocate the buffers
        for fr in frames.values():
            fr(w0.events, w0.t0_us, w0.dt_us, omegas[0])
        cost = {name: [] for name in ("voxelizer", *KINDS)}
        for w, om in zip(wins, omegas):
            cost["voxelizer"].append(median_cpu_s(lambda: vox(w.events, w.t0_us, w.dt_us), args.repeats))
            for kind, fr in frames.items():
                cost[kind].append(median_cpu_s(lambda: fr(w.events, w.t0_us, w.dt_us, om), args.repeats))
        n_ev = np.array([len(w.events) for w in wins])
        print(f"{seq}: {cam.width}x{cam.height}{' (distorted)' if cam.is_distorted else ''}, {len(wins)} windows "
              f"of 50 ms, events per window median {np.median(n_ev) / 1e3:.0f} k, p95 "
              f"{np.percentile(n_ev, 95) / 1e3:.0f} k, max {n_ev.max() / 1e3:.0f} k; CPU ms per window, 1 thread")
        ref = np.median(cost["voxelizer"])
        print(f"  {'method':34s} {'median ms':>10s} {'p95 ms':>8s} {'x voxelizer':>12s} {'ns/event':>9s}")
        for name, c in cost.items():
            c = np.array(c) * 1e3
            label = "Voxelizer T=5 128x96 (reference)" if name == "voxelizer" else f"EventFrames {name}"
            print(f"  {label:34s} {np.median(c):10.2f} {np.percentile(c, 95):8.2f} "
                  f"{np.median(c) / (ref * 1e3):12.2f} {np.median(c / np.maximum(n_ev, 1) * 1e6):9.1f}")
        if cam.width * cam.height >= 346 * 260:
            met = all(np.median(cost[k]) * 1e3 <= BUDGET_MS for k in KINDS)
            ok &= met
            print(f"  budget ({BUDGET_MS:.0f} ms per window at 346x260, median): {'met' if met else 'NOT met'}")
    print(f"346x260 budget: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
