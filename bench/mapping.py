"""Mapping benchmarks: ISAM2 update time per keyframe, fusion throughput, map memory on revisits.

Floors (issue 5): ISAM2 median update <= 10 ms per keyframe at 1 000 keyframes, growing
sub-linearly (100 -> 5 000); fusion >= 5 M points/s; map memory after fusing the same room 10 times
<= 1.2x the memory after once. Prints wall-clock and process-CPU figures (the machine is shared:
CPU time is the one-core figure), medians of repeats, and ratios measured in the same run.

    .venv/bin/python bench/mapping.py [--keyframes 100,1000,5000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from event3r_stream.mapping import synthetic as syn  # noqa: E402
from event3r_stream.mapping.fusion import FusionConfig, FusionMap  # noqa: E402
from event3r_stream.mapping.posegraph import PoseGraph  # noqa: E402
from event3r_stream.mapping.sim3 import Sim3, so3_exp  # noqa: E402

W, H, F = 346, 260, 250.0  # DAVIS346-sized pointmaps
SIGMAS = np.full(7, 0.01)


def isam2_update_times(sizes: list[int], covisible: int = 3, loop_every: int = 50) -> dict[int, tuple[float, float]]:
    """Median wall and CPU time of one keyframe's update (node + covisibility edges), per graph size.

    A keyframe walks a long corridor-like loop; every ``loop_every`` keyframes one loop closure
    to a keyframe 40 back is added (its update iterates more, and counts too). The median is over
    the 50 updates before each size.
    """
    rng = np.random.default_rng(0)
    n = max(sizes)
    T = syn.loop_trajectory(n, radius=0.02 * n)
    truth = [Sim3.from_pose(t) for t in T]
    g = PoseGraph()
    walls, cpus, out = [], [], {}
    for k in range(n):
        w0, c0 = time.perf_counter(), time.process_time()
        g.add_keyframe(k, truth[k] if k == 0 else g.pose(k - 1) @ (truth[k - 1].inverse() @ truth[k]))
        for j in range(max(0, k - covisible), k):
            rel = truth[j].inverse() @ truth[k]
            g.add_between(j, k, Sim3(so3_exp(rng.normal(size=3) * 0.002) @ rel.R, rel.t + rng.normal(size=3) * 0.005,
                                     rel.s), SIGMAS)
        if k >= 40 and k % loop_every == 0:
            g.add_loop(k, k - 40, truth[k].inverse() @ truth[k - 40], SIGMAS)
        g.update()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        if k + 1 in sizes:
            out[k + 1] = (statistics.median(walls[-50:]), statistics.median(cpus[-50:]))
    return out


def room_views(n: int, rng: np.random.Generator, rel_noise: float = 0.003) -> list[tuple[np.ndarray, np.ndarray, Sim3]]:
    T = syn.loop_trajectory(n)
    K = syn.pinhole(W, H, F)
    views = []
    for t in T:
        pts, conf = syn.noisy(syn.room_pointmap(t, K, W, H), rng, rel_noise)
        views.append((pts.astype(np.float32), conf.astype(np.float32), Sim3.from_pose(t)))
    return views


def timed(fn, repeats: int) -> tuple[float, float]:
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def fusion_throughput(repeats: int, voxel: float) -> dict[str, tuple[float, float]]:
    """Points per second: fusing new keyframes, and re-fusing them all after a pose change."""
    views = room_views(12, np.random.default_rng(1))
    n_points = sum(v[0].shape[0] * v[0].shape[1] for v in views)
    maps: list[FusionMap] = []

    def fuse_new() -> None:
        fmap = FusionMap(FusionConfig(voxel_size=voxel))
        for k, (pts, conf, pose) in enumerate(views):
            fmap.add_keyframe(k, pts, conf, pose)
        maps.append(fmap)

    new = timed(fuse_new, repeats)
    fmap = maps[-1]
    shift = [Sim3(so3_exp([0.0, 0.01, 0.0]), [0.03, 0.0, 0.0], 1.0), Sim3.identity()]
    state = {"i": 0}

    def refuse() -> None:  # every keyframe moves (a loop closure): take out and add back
        state["i"] ^= 1
        fmap.set_poses({k: shift[state["i"]] @ pose for k, (_, _, pose) in enumerate(views)})

    moved = timed(refuse, repeats)
    keys = np.random.default_rng(2).integers(0, 1 << 62, n_points)
    ref = timed(lambda: np.sort(keys), repeats)
    return {
        "fuse new keyframes": (n_points / new[0], n_points / new[1]),
        "re-fuse moved keyframes (out + in)": (2 * n_points / moved[0], 2 * n_points / moved[1]),
        "reference: np.sort of as many int64": (n_points / ref[0], n_points / ref[1]),
    }


def revisit_memory(voxel: float, passes: int = 10) -> dict[str, tuple[int, int]]:
    """Map memory after one pass through the room and after ``passes`` passes.

    Revisit: each pass brings new predictions of the same keyframes (noise redrawn, averaged in)
    and pose corrections (the pose graph after a loop closure), as a camera circling the room
    does. New keyframes: each pass adds fresh keyframes of the same room (new ids); then the world
    map is what stays bounded, while the keyframe store grows with the keyframes kept.
    """
    rng = np.random.default_rng(3)
    fmap = FusionMap(FusionConfig(voxel_size=voxel))
    for k, (pts, conf, pose) in enumerate(room_views(12, rng)):
        fmap.add_keyframe(k, pts, conf, pose)
    once_total, once_map = fmap.nbytes, fmap.map_nbytes
    for _ in range(passes - 1):
        views = room_views(12, rng)
        for k, (pts, conf, _) in enumerate(views):
            fmap.update_keyframe(k, pts, conf)
        fmap.set_poses({k: Sim3(so3_exp(rng.normal(size=3) * 0.002), rng.normal(size=3) * 0.005, 1.0) @ pose
                        for k, (_, _, pose) in enumerate(views)})
        fmap.delta(fmap.version - 1)  # a publisher takes its deltas
    fresh = FusionMap(FusionConfig(voxel_size=voxel))
    first_map = 0
    for p in range(passes):
        for k, (pts, conf, pose) in enumerate(room_views(12, rng)):
            fresh.add_keyframe(12 * p + k, pts, conf, pose)
        first_map = first_map or fresh.map_nbytes
    return {
        "revisits, whole map (cells + keyframes)": (once_total, fmap.nbytes),
        "revisits, world map cells": (once_map, fmap.map_nbytes),
        "new keyframes each pass, world map cells": (first_map, fresh.map_nbytes),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", default="100,1000,5000")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--voxel", type=float, default=0.02)
    args = ap.parse_args()
    sizes = sorted(int(s) for s in args.keyframes.split(","))

    print("ISAM2 (Similarity3 nodes, 3 covisibility edges each, a loop closure every 50 keyframes)")
    times = isam2_update_times(sizes)
    base = times[sizes[0]][1]
    for n, (wall, cpu) in times.items():
        print(f"  {n:>6} keyframes: median update {1e3 * wall:7.2f} ms wall, {1e3 * cpu:7.2f} ms CPU"
              f"   ({cpu / base:5.2f}x the CPU time at {sizes[0]}, keyframes x{n / sizes[0]:.0f})")

    print(f"fusion ({W}x{H} pointmaps, 12 keyframes of a room, voxel {args.voxel} m, median of {args.repeats})")
    rates = fusion_throughput(args.repeats, args.voxel)
    ref_cpu = rates["reference: np.sort of as many int64"][1]
    for name, (wall, cpu) in rates.items():
        print(f"  {name:<38} {wall / 1e6:6.2f} M points/s wall, {cpu / 1e6:6.2f} M points/s CPU"
              f"   ({cpu / ref_cpu:4.2f}x the sort)")

    print("map memory, fusing the same room 10 times")
    for name, (once, ten) in revisit_memory(args.voxel).items():
        print(f"  {name:<42} once {once / 2**20:7.2f} MiB, 10 times {ten / 2**20:7.2f} MiB   ratio {ten / once:5.2f}")


if __name__ == "__main__":
    main()
