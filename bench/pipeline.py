"""Pipeline benchmark: realtime factor, per-window latency, and memory over a long stream.

1. Offline run of the tiny model (the shipped checkpoint) over the demo sequence: the realtime
   factor (input seconds / wall seconds; floor 1.0 with 50 ms windows), per-window compute and
   end-to-end latency percentiles, next to the bare model cost per window (encode the window,
   decode the pair in both orders) measured in the same run.
2. Memory (RSS) over a long stream (default 10 minutes of input): the demo sequence replayed
   over and over, time-shifted, so that the camera keeps revisiting the same room and the map
   stops growing; RSS is sampled every simulated minute (floor: flat once the map stops growing).

   The realtime factor of the configured front end (geometric + Event3R by default; with the
   recording's IMU when it has one, then with it and one KLT step a window (``[frontend]
   substeps = 1``: no sub-frames), and without it) is printed next to the network-only loop's on
   the same recording, all measured in this run, after a first pass of the recording that is not
   counted (it pays for the file's pages and the kernels compiled at the recording's size: the
   run measured first was 10-40 % slower than the same code run second).

    .venv/bin/python bench/pipeline.py [--minutes 10] [--threads N] [--checkpoint PATH] [--sequence FILE.h5]
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from event3r_stream.assembly import build_runner, load_model
from event3r_stream.commands._pipeline import recording_imu
from event3r_stream.config import load_config
from event3r_stream.events import Events
from event3r_stream.io import open_recording
from event3r_stream.io.files import atomic_path
from event3r_stream.sim.catalogue import lookup
from event3r_stream.sim.sequence import simulate_file
from event3r_stream.voxel import Voxelizer
from event3r_stream.windowing import Windower


def rss_mb() -> float:
    """Current resident set size (Linux /proc), MB."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize() / 2**20


def demo_sequence(folder: Path) -> Path:
    spec = lookup("demo")
    path = folder / f"{spec.name}_{spec.duration:g}s.h5"
    if not path.is_file():
        torch.set_num_threads(1)
        simulate_file(spec, path)
    return path


def model_cost_ms(predictor, rec, repeats: int = 30) -> float:
    """Median bare model cost per window: encode the window, both orders against a keyframe."""
    mc = predictor.config
    vox = Voxelizer(rec.camera, bins=mc.bins, size=(mc.width, mc.height))
    grids = [vox(w.events, w.t0_us, w.dt_us) for w in Windower(min_events=200).windows(rec.chunks())][:repeats + 1]
    kf = predictor.encode(grids[0])
    times = []
    for g in grids[1:]:
        t0 = time.perf_counter()
        predictor.predict_encoded(kf, predictor.encode(g)).numpy()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def plain_loop_ms(cfg: dict, predictor, rec, out: Path) -> float:
    """Wall ms per window of the same reconstruction as a plain loop on one thread (voxelize,
    then ``step`` encodes, pairs and maps): the reference for the runner's encoder thread."""
    plain = build_runner(cfg, rec.camera, out, live=False, predictor=predictor, origin_us=0)
    windows = list(plain.windower.windows(rec.chunks(), rec.time_range()[1] + 1))
    t0 = time.perf_counter()
    for w in windows:
        vox = plain.voxelizer(w.events, w.t0_us, w.dt_us)
        plain.recon.step(vox, w.t_ref_s, w.index, encoded=plain.recon.encode(vox, w))
    return (time.perf_counter() - t0) / len(windows) * 1e3


def front_end_ratio(cfg: dict, predictor, path: Path, out: Path) -> None:
    """Realtime factor of the configured front end (with the recording's IMU when it has one, with
    it and one KLT step a window, and without it) and of the network-only loop on the same
    recording, one after the other in this run."""
    factors = {}
    with open_recording(path) as rec:
        mode = cfg.get("frontend", {}).get("mode", "both")
        imu = recording_imu(rec)
        runs = [(mode, mode, None, {}), ("network only", "network", None, {})]
        if imu is not None:
            runs.insert(0, (f"{mode} + IMU", mode, imu, {}))
            runs.insert(1, (f"{mode} + IMU, one KLT step", mode, imu, {"substeps": 1}))  # no sub-frames
        for i, (name, m, feed, extra) in enumerate([runs[0], *runs]):  # the first pass warms up (not counted):
            # the first run of a recording pays for its file pages and kernels compiled at its sensor size
            mode_cfg = {**cfg, "frontend": {**cfg.get("frontend", {}), "mode": m, **extra}}
            t0 = (rec.time_range()[0] // 50_000) * 50_000
            tag = f"{path.stem}_{m}{'_imu' if feed else ''}{'_one_step' if extra else ''}"
            runner = build_runner(mode_cfg, rec.camera, out / tag, live=False, predictor=predictor, origin_us=t0,
                                  imu=feed)
            rtf = runner.run(rec.chunks(t0), rec.time_range()[1] + 1)["realtime_factor"]
            if i:
                factors[name] = rtf
    ref = factors["network only"]
    print(f"  {path.stem}: realtime factor (floor 1.0), same run: "
          + ", ".join(f"{name} {rtf:.2f} ({rtf / ref:.2f}x)" for name, rtf in factors.items()))


def looped(rec, minutes: float) -> Iterator[Events]:
    """The recording again and again, each pass shifted to start where the last one ended."""
    t_first, t_last = rec.time_range()
    span = t_last + 1 - t_first
    passes = int(np.ceil(minutes * 60e6 / span))
    for k in range(passes):
        for chunk in rec.chunks():
            yield Events(chunk.x, chunk.y, chunk.t + k * span, chunk.p, chunk.width, chunk.height)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the long stream (input minutes)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: the config's)")
    ap.add_argument("--checkpoint", default="default")
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--sequence", type=Path, action="append", default=[],
                    help="also compare the front ends' realtime factors on this recording (repeatable)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = load_config("pipeline", "default")
    threads = cfg["model"]["threads"] if args.threads is None else args.threads
    cfg["model"] = {**cfg["model"], "checkpoint": args.checkpoint, "threads": threads, "device": "cpu"}
    predictor = load_model(cfg)
    seq = demo_sequence(args.out)
    with open_recording(seq) as rec:
        ref = model_cost_ms(predictor, rec)
        with threadpool_limits(limits=1, user_api="blas"):  # as in a run
            plain = plain_loop_ms(cfg, predictor, rec, args.out / "plain")
        runner = build_runner(cfg, rec.camera, args.out / "run", live=False, predictor=predictor, origin_us=0)
        s = runner.run(rec.chunks(), rec.time_range()[1] + 1)
        wall = s["wall_s"] / s["windows"] * 1e3
        print(f"offline run, {s['windows']} windows of 50 ms, tiny, {threads} torch thread(s):")
        print(f"  realtime factor {s['realtime_factor']:.2f} (floor 1.0): {wall:.1f} ms of wall time per window")
        print(f"  the same windows as a plain loop on one thread (same run) {plain:.1f} ms per window: "
              f"runner/plain = {wall / plain:.2f}x")
        print(f"  compute per window (encoder + main thread, overlapping across windows) p50 "
              f"{s['compute_ms_p50']:.1f} ms, p95 {s['compute_ms_p95']:.1f} ms; "
              f"end-to-end latency p50 {s['latency_ms_p50']:.1f} ms, p95 {s['latency_ms_p95']:.1f} ms")
        print(f"  bare model per window (same run) {ref:.1f} ms: pipeline/model = {s['compute_ms_p50'] / ref:.2f}x")
        for extra in [seq, *args.sequence]:
            front_end_ratio(cfg, predictor, extra, args.out)

        samples: list[tuple[float, float, int, int, float]] = []  # minute, RSS, cells, keyframes, RTF
        no_flush = {**cfg, "run": {**cfg["run"], "flush_s": 1e9}}  # outputs once, at the end
        runner = build_runner(no_flush, rec.camera, args.out / "long", live=False, predictor=predictor, origin_us=0)
        next_minute, last_wall = [1.0], [time.perf_counter()]

        def progress(windows: int, stream_s: float) -> None:
            if stream_s >= next_minute[0] * 60:
                now = time.perf_counter()
                samples.append((stream_s / 60, rss_mb(), len(runner.recon.fmap or []), len(runner.recon.keyframes),
                                60 / (now - last_wall[0])))
                print(f"  minute {samples[-1][0]:5.1f}: RSS {samples[-1][1]:7.1f} MB, map {samples[-1][2]} cells, "
                      f"{samples[-1][3]} keyframes, realtime factor of the minute {samples[-1][4]:.2f}", flush=True)
                next_minute[0] += 1.0
                last_wall[0] = now

        runner.progress = progress
        print(f"long stream: the {rec.time_range()[1] / 1e6:.1f} s demo sequence looped for {args.minutes:g} minutes")
        s = runner.run(looped(rec, args.minutes))
    if len(samples) >= 2:
        first, last = samples[0][1], samples[-1][1]
        print(f"  RSS after minute {samples[0][0]:.0f}: {first:.1f} MB, after minute {samples[-1][0]:.0f}: "
              f"{last:.1f} MB: ratio {last / first:.3f} (flat = 1.0); realtime factor {s['realtime_factor']:.2f}")
        figure = args.out / "pipeline_long_stream.png"
        long_stream_figure(figure, samples)
        print(f"  picture: {figure}")


def long_stream_figure(path: Path, samples: list[tuple[float, float, int, int, float]]) -> None:
    """RSS and map size, and the realtime factor, minute by minute over the long stream."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    minute, rss, cells, _, rtf = (np.array(c, dtype=float) for c in zip(*samples))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    top.plot(minute, rss, "o-", label="RSS (MB)")
    top.set_ylim(0, 1.2 * rss.max())
    top.set_ylabel("RSS (MB)")
    right = top.twinx()
    right.plot(minute, cells / 1e3, "s--", color="tab:orange", label="map (k cells)")
    right.set_ylim(0, 1.2 * max(cells.max() / 1e3, 1e-3))
    right.set_ylabel("map (k cells)")
    top.legend(handles=top.lines + right.lines, loc="lower right", fontsize=8)
    bottom.plot(minute, rtf, "o-", color="tab:green")
    bottom.axhline(1.0, color="grey", lw=0.8, ls=":")
    bottom.set_ylim(0, 1.2 * rtf.max())
    bottom.set_ylabel("realtime factor")
    bottom.set_xlabel("input minute")
    fig.suptitle("bench/pipeline.py: the demo sequence looped", fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)


if __name__ == "__main__":
    main()
