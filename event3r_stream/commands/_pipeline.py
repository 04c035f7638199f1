"""What ``run``, ``live`` and ``demo`` share: flags, building the runner, the progress and summary."""

from __future__ import annotations

import argparse
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Iterable

from tqdm import tqdm

from .. import interrupts
from ..camera import Camera
from ..config import load_config
from ..errors import InputError
from ..events import Events
from ..io import Recording
from ..io.sources import replay
from ..io.transport import add_zenoh_arguments, open_session, run_publisher, session_config
from ..assembly import build_runner, check_config, load_model, warm_up
from ..runner import ImuInput, Runner


WARMING_UP = "loading the model and warming up the pipeline"  # printed once a publishing session is open


def add_pipeline_arguments(p: argparse.ArgumentParser, out_default: str | None = None) -> None:
    """Flags of every command that runs the pipeline."""
    p.add_argument("--out", type=Path, required=out_default is None, default=out_default, metavar="DIR",
                   help="output folder: trajectory.tum, keyframes.h5, map.ply, summary.json")
    p.add_argument("--config", default="default", metavar="NAME|FILE",
                   help="pipeline config (configs/pipeline/NAME.toml or a TOML file)")
    p.add_argument("--checkpoint", metavar="PATH", help="model checkpoint (default: the shipped one)")
    p.add_argument("--device", metavar="DEV", help="torch device: auto, cpu, cuda, cuda:1 ...")
    p.add_argument("--threads", type=int, metavar="N", help="torch CPU threads")
    p.add_argument("--window-ms", type=float, metavar="MS", help="window length (default 50)")
    p.add_argument("--stride-ms", type=float, metavar="MS", help="window stride (default: the window length)")
    p.add_argument("--viewer", type=Path, metavar="FILE.rrd",
                   help="also record the camera path and map for the rerun viewer (off by default)")
    p.add_argument("--zenoh", action=argparse.BooleanOptionalAction, default=True,
                   help="publish poses, keyframes and the map over zenoh (default on, loopback)")
    add_zenoh_arguments(p)


def pipeline_config(args: argparse.Namespace) -> dict[str, Any]:
    """The pipeline config with the command-line overrides applied."""
    cfg = load_config("pipeline", args.config)
    window, model = dict(cfg.get("window", {})), dict(cfg.get("model", {}))
    if args.window_ms is not None:
        window["dt_ms"] = args.window_ms
    if args.stride_ms is not None:
        window["stride_ms"] = args.stride_ms
    elif args.window_ms is not None:
        window["stride_ms"] = args.window_ms
    for key in ("checkpoint", "device", "threads"):
        if getattr(args, key) is not None:
            model[key] = getattr(args, key)
    if window.get("dt_ms", 50.0) <= 0 or window.get("stride_ms", 50.0) <= 0:
        raise InputError("--window-ms/--stride-ms", "window length and stride must be positive")
    return check_config({**cfg, "window": window, "model": model}, str(args.config))


def execute(
    args: argparse.Namespace,
    cfg: dict[str, Any],
    camera: Camera,
    chunks: Iterable[Events],
    *,
    live: bool,
    total_s: float | None = None,
    rectify_map=None,
    predictor=None,
    session=None,
    origin_us: int | None = None,
    t_end_us: int | None = None,
    imu: ImuInput | None = None,
) -> dict[str, Any]:
    """Run the pipeline over ``chunks`` with a progress bar and zenoh (unless ``--no-zenoh``);
    prints and returns the summary. ``session``: an open zenoh session to publish on; ``imu``:
    the source's IMU."""
    with ExitStack() as stack:
        publisher = None
        if args.zenoh:
            if session is None:
                session = open_session(session_config(args))
                stack.callback(session.close)
            publisher = run_publisher(session, args)
        bar = stack.enter_context(tqdm(total=total_s, unit="s", desc="stream", file=sys.stderr, disable=None,
                                       bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} s [{elapsed}<{remaining}]"))

        def progress(windows: int, stream_s: float) -> None:
            bar.n = stream_s
            bar.set_postfix(windows=windows, refresh=False)
            bar.update(0)

        runner = build_runner(cfg, camera, args.out, live=live, rectify_map=rectify_map,
                              publisher=publisher, predictor=predictor, progress=progress, origin_us=origin_us,
                              viewer_path=args.viewer, imu=imu)
        try:
            summary = runner.run(chunks, t_end_us)
        finally:
            bar.close()
            print_summary(runner.counts(), runner, args.out)
    return summary


def run_recording(args: argparse.Namespace, cfg: dict[str, Any], rec: Recording, start_s: float | None = None,
                  end_s: float | None = None, speed: float | None = None) -> dict[str, Any]:
    """Offline run over ``rec`` in ``[start_s, end_s)`` (``speed``: real-time replay factor).

    Windows start on multiples of the stride in the input's time base, or at ``start_s``."""
    camera = rec.camera or Camera.default_for(*rec.sensor_size)
    t_first = rec.time_range()[0]
    t0, t1 = time_span(rec, cfg, start_s, end_s)
    with ExitStack() as stack:
        session = None
        if args.zenoh:  # first: listeners join, and hear a run stopped in its warm-up
            session = open_session(session_config(args))
            stack.callback(session.close)
        try:
            print(WARMING_UP, flush=True)
            predictor = load_model(cfg)
            warm_up(cfg, predictor)  # one-time costs before the run's clock starts, as for live
        except BaseException as exc:
            if session is not None:
                final_status(session, args, ended_state(exc))
            raise
        return execute(args, cfg, camera, replay(rec, t0, t1, speed=speed), live=False,
                       total_s=max(t1 - max(t0, t_first), 0) * 1e-6, rectify_map=getattr(rec, "rectify_map", None),
                       predictor=predictor, session=session, origin_us=t0, t_end_us=t1, imu=recording_imu(rec))


def time_span(rec: Recording, cfg: dict[str, Any], start_s: float | None, end_s: float | None) -> tuple[int, int]:
    """``[t0, t1)`` in microseconds of an offline run over ``rec``: from ``start_s``, else the
    first event's stride multiple; to ``end_s``, else past the last event."""
    t_first, t_last = rec.time_range()
    stride_us = int(round(cfg["window"].get("stride_ms", 50.0) * 1000))
    t0 = (t_first // stride_us) * stride_us if start_s is None else int(round(start_s * 1e6))
    return t0, t_last + 1 if end_s is None else int(round(end_s * 1e6))


def recording_imu(rec: Recording) -> ImuInput | None:
    """The recording's IMU, if it has samples."""
    samples = rec.imu()
    return None if samples is None or not len(samples) else ImuInput.from_samples(samples, rec.imu_calibration)


def ended_state(exc: BaseException) -> str:
    """How a run that stopped on ``exc`` before its first window ended, as the wire says it.
    (An import cut by Ctrl-C may end in an ImportError: the flag tells.)"""
    return "interrupted" if isinstance(exc, KeyboardInterrupt) or interrupts.requested() else "failed"


def final_status(session, args: argparse.Namespace, state: str) -> None:
    """Stopped before the run began (no window processed, no files written): listeners still
    learn how it ended."""
    with interrupts.deferred():
        run_publisher(session, args).close(state)


def print_summary(counts: dict[str, Any], runner: Runner, out: Path) -> None:
    """The closing lines of every pipeline command."""
    c = counts
    print(f"{c['windows']} windows ({c['dropped_windows']} dropped, {runner.windower.stats.skipped} skipped), "
          f"{c['keyframes']} keyframes, {c['map_points']} map points, {c['events']} events")
    print(f"{c['stream_s']:.2f} s of events in {c['wall_s']:.2f} s: realtime factor {c['realtime_factor']:.2f}, "
          f"latency p50 {c['latency_ms_p50']:.1f} ms, p95 {c['latency_ms_p95']:.1f} ms; "
          f"then {c['finish_s']:.2f} s to finish the map and write the outputs")
    print(f"outputs in {out}/ (trajectory.tum, keyframes.h5, map.ply, summary.json)")
