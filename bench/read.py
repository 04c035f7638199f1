"""Read throughput per format: files of the real layouts built in a temp folder, read in chunks.

Floors (issues 2, 15): ECD text and ROS bags >= 10 M events/s, project HDF5 >= 50 M events/s. Prints wall-clock and
process-CPU rates (the machine is shared: CPU time is the one-core figure), median of repeats.
Each read is the full path users get: ``open_recording(...).chunks()`` with validation.

    .venv/bin/python bench/read.py [--events N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import faery
import h5py
import hdf5plugin
import numpy as np

from event3r_stream.camera import Camera
from event3r_stream.events import Events
from event3r_stream.io import open_recording
from event3r_stream.io.project_h5 import write_project_h5
from event3r_stream.io.rosbag import write_bag


def make_events(n: int, w: int, h: int) -> Events:
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(1_000_000, 1_000_000 + n // 2, n))  # ~2 M events/s
    return Events.from_arrays(rng.integers(0, w, n), rng.integers(0, h, n), t, rng.integers(0, 2, n), w, h)


def write_ecd(folder: Path, ev: Events) -> Path:
    folder.mkdir()
    with open(folder / "events.txt", "w") as fh:
        for a in range(0, len(ev), 200_000):
            s = slice(a, a + 200_000)
            fh.write("".join(f"{t / 1e6:.9f} {x} {y} {int(p > 0)}\n"
                             for t, x, y, p in zip(ev.t[s], ev.x[s], ev.y[s], ev.p[s])))
    return folder


def write_dsec(path: Path, ev: Events) -> Path:
    blosc = hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)
    rel = ev.t - ev.t[0]
    with h5py.File(path, "w") as f:
        for name, a in (("x", ev.x), ("y", ev.y), ("t", rel.astype(np.uint32)), ("p", (ev.p > 0).astype(np.uint8))):
            f.create_dataset(f"events/{name}", data=a, chunks=(1 << 16,), **blosc)
        f["t_offset"] = np.int64(ev.t[0])
        f["ms_to_idx"] = np.searchsorted(rel, 1000 * np.arange(rel[-1] // 1000 + 1)).astype(np.uint64)
    return path


def write_faery(path: Path, ev: Events, version: str | None) -> Path:
    arr = np.zeros(len(ev), dtype=faery.EVENTS_DTYPE)
    arr["t"], arr["x"], arr["y"], arr["on"] = ev.t, ev.x, ev.y, ev.p > 0
    faery.events_stream_from_array(arr, ev.sensor_size).to_file(path, version=version, zero_t0=False)
    return path


def read_rate(path: Path, repeats: int) -> tuple[float, float, int]:
    walls, cpus, n = [], [], 0
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        with open_recording(path) as rec:
            n = sum(len(c) for c in rec.chunks())
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return n / statistics.median(walls) / 1e6, n / statistics.median(cpus) / 1e6, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=4_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    n = args.events
    ev = make_events(n, 640, 480)
    small = make_events(n, 240, 180)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        files = {
            "project HDF5": write_project_h5(d / "p.h5", ev, Camera.default_for(640, 480)),
            "DSEC h5 (Blosc zstd)": write_dsec(d / "events.h5", ev),
            "ECD text": write_ecd(d / "ecd", small),
            "Prophesee EVT3 raw": write_faery(d / "a.raw", ev, "evt3"),
            "Prophesee EVT2 raw": write_faery(d / "b.raw", ev, "evt2"),
            "AEDAT4 (faery, lz4)": write_faery(d / "c.aedat4", ev, None),
            "npy (memory map)": d / "e.npy",
            # dvs_msgs/EventArray of 10 ms (about 20k events, the rate of a busy DAVIS)
            "ROS 1 bag": write_bag(d / "r.bag", [ev], 1, message_us=10_000),
            "ROS 2 bag (sqlite3)": write_bag(d / "r2", [ev], 2, message_us=10_000),
            "ROS 2 bag (mcap)": write_bag(d / "r3", [ev], 2, message_us=10_000, storage="mcap"),
            "ROS 1 bag, 1 ms arrays": write_bag(d / "s.bag", [ev], 1, message_us=1_000),
        }
        arr = np.zeros(n, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
        for f in "txyp":
            arr[f] = getattr(ev, f)
        np.save(files["npy (memory map)"], arr)
        floors = {"project HDF5": 50, "ECD text": 10, "ROS 1 bag": 10, "ROS 2 bag (sqlite3)": 10, "ROS 2 bag (mcap)": 10}
        open_recording(files["ECD text"]).event_count()  # compile (or load) the text parser first
        print(f"read {n / 1e6:.1f} M events per format, chunks of 1 M, median of {args.repeats}")
        print(f"{'format':24s} {'wall M ev/s':>12s} {'cpu M ev/s':>12s}  floor")
        for name, path in files.items():
            wall, cpu, count = read_rate(path, args.repeats)
            assert count == n, (name, count)
            floor = floors.get(name)
            verdict = "" if floor is None else f"{floor} M ev/s: {'met' if cpu >= floor else 'NOT met'} (cpu)"
            print(f"{name:24s} {wall:12.1f} {cpu:12.1f}  {verdict}")


if __name__ == "__main__":
    main()
