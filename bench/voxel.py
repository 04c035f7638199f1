"""Voxelizer throughput against a naive np.add.at reference (E2VID style), in one run, on one core.

5 M events (uniformly random pixels: the worst case for the cache) from a 346x260 sensor, T = 5,
onto two grids: the sensor's own (against E2VID's ``events_to_voxel_grid``) and the tiny model's
128x96 (what the pipeline does; against :func:`reference_voxels`, the formula with np.add.at).
Floors (issue 2): 20x the reference and >= 100 M events/s. Prints wall-clock and process-CPU
rates (CPU time is the one-core figure on a shared machine), the median of several repeats, and
the agreement with the reference.

    .venv/bin/python bench/voxel.py [--events N] [--repeats R]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from event3r_stream.camera import Camera  # noqa: E402
from event3r_stream.events import Events  # noqa: E402
from event3r_stream.voxel import Voxelizer, reference_voxels  # noqa: E402

W, H, T = 346, 260, 5


def e2vid_reference(events: np.ndarray, num_bins: int, width: int, height: int) -> np.ndarray:
    """E2VID's ``events_to_voxel_grid`` (numpy): events (N, 4) float64 rows [t, x, y, p]."""
    voxel_grid = np.zeros((num_bins, height, width), np.float32).ravel()
    first, last = events[0, 0], events[-1, 0]
    delta = (last - first) or 1.0
    ts = (num_bins - 1) * (events[:, 0] - first) / delta
    xs, ys = events[:, 1].astype(np.int64), events[:, 2].astype(np.int64)
    pols = events[:, 3].copy()
    pols[pols == 0] = -1
    tis = ts.astype(np.int64)
    dts = ts - tis
    valid = tis < num_bins
    np.add.at(voxel_grid, xs[valid] + ys[valid] * width + tis[valid] * width * height, (pols * (1.0 - dts))[valid])
    valid = (tis + 1) < num_bins
    np.add.at(voxel_grid, xs[valid] + ys[valid] * width + (tis[valid] + 1) * width * height, (pols * dts)[valid])
    return voxel_grid.reshape(num_bins, height, width)


def timed(fn, repeats: int) -> tuple[float, float, object]:
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=5_000_000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    n = args.events
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 50_000, n))
    ev = Events.from_arrays(rng.integers(0, W, n), rng.integers(0, H, n), t, rng.integers(0, 2, n), W, H)
    cam = Camera.default_for(W, H)
    rows = np.column_stack([ev.t, ev.x, ev.y, ev.p > 0]).astype(np.float64)
    # E2VID normalizes by the first and last event; give ours the same bounds for the comparison
    t0, dt = int(ev.t[0]), int(ev.t[-1] - ev.t[0])
    ok = True
    for label, size in (("sensor grid 346x260", None), ("model grid 128x96", (128, 96))):
        vox = Voxelizer(cam, T, size=size)
        vox(ev[:100], 0, 50_000)  # compile (or load the cached kernel)
        if size is None:
            ref_name, reference = "naive np.add.at (E2VID)", lambda: e2vid_reference(rows.copy(), T, W, H)
        else:
            ref_name, reference = "np.add.at (reference_voxels)", lambda: reference_voxels(
                ev, t0, dt, T, vox.pixel_index, vox.width, vox.height)
        ref_wall, ref_cpu, ref = timed(reference, max(2, args.repeats // 3))
        our_wall, our_cpu, ours = timed(lambda: vox(ev, t0, dt), args.repeats)
        th_wall, th_cpu, th = timed(lambda: vox.torch(ev, t0, dt), max(2, args.repeats // 3))
        scale = float(np.abs(ref).max())  # float32 sums of ~400 events a cell: compare relative to the largest
        err = float(np.abs(ours - ref).max()) / scale
        err_t = float(np.abs(th.numpy() - ref).max()) / scale
        print(f"voxelize {n / 1e6:.1f} M events, {W}x{H} sensor onto the {label}, T={T}, 1 thread; median of repeats")
        print(f"  {'method':30s} {'wall M ev/s':>12s} {'cpu M ev/s':>12s} {'x ref (cpu)':>12s}")
        for name, wall, cpu in ((ref_name, ref_wall, ref_cpu), ("Voxelizer (numba)", our_wall, our_cpu),
                                ("Voxelizer.torch (cpu)", th_wall, th_cpu)):
            print(f"  {name:30s} {n / wall / 1e6:12.1f} {n / cpu / 1e6:12.1f} {ref_cpu / cpu:12.1f}")
        print(f"  max |ours - ref| / max |ref| = {err:.1e}, max |torch - ref| / max |ref| = {err_t:.1e}")
        met = ref_cpu / our_cpu >= 20 and n / our_cpu / 1e6 >= 100
        ok &= met
        print(f"  floor (20x the reference and >= 100 M events/s, CPU time): {'met' if met else 'NOT met'}")
    print(f"both grids: floor {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
