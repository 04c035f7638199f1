"""``event3r-stream live``: reconstruct events arriving on a zenoh key (live mode: windows are
dropped, oldest first, when inference falls behind; the drops are counted and published)."""

from __future__ import annotations

import argparse
import time

from ..camera import Camera
from ..errors import InputError
from ..io import open_recording
from ..io.rosbag import add_topic_arguments, topic_options
from ..io.transport import EventSubscriber, open_session, session_config
from ..assembly import load_model, warm_up
from ._pipeline import WARMING_UP, add_pipeline_arguments, ended_state, execute, final_status, pipeline_config

HELP = "reconstruct live events from zenoh (event3r/<run>/events, or --events-key)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--events-key", metavar="KEY", help="zenoh key of the event packets (default event3r/<run>/events)")
    p.add_argument("--calibration", metavar="FILE",
                   help="a recording whose calibration to use (default: a 60-degree pinhole guess)")
    p.add_argument("--wait", type=float, default=0.0, metavar="S",
                   help="give up if no packet arrives within S seconds (default: wait forever)")
    add_topic_arguments(p)  # of the --calibration recording
    add_pipeline_arguments(p)


def run(args: argparse.Namespace) -> int:
    args.zenoh = True  # the input comes over zenoh; results go out on the same session
    cfg = pipeline_config(args)
    session = open_session(session_config(args))  # first: listeners join while the model loads
    try:
        try:
            print(WARMING_UP, flush=True)
            predictor = load_model(cfg)  # before the events come: loading it after would start the run behind them
            warm_up(cfg, predictor)
            sub = EventSubscriber(session, args.run, key=args.events_key)
            first = _first_packet(sub, args.wait)
            camera = _camera(args.calibration, first.sensor_size, topic_options(args))
        except BaseException as exc:
            final_status(session, args, ended_state(exc))
            raise

        def chunks():
            yield first
            yield from sub

        execute(args, cfg, camera, chunks(), live=True, session=session, predictor=predictor)
        stats = sub.stats()
        print(f"event packets: {stats['received']} received, {stats['malformed']} malformed (skipped), "
              f"{stats['lost']} lost")
        sub.close()
    finally:
        session.close()
    return 0


def _first_packet(sub: EventSubscriber, wait_s: float):
    print(f"waiting for events on {sub.key}", flush=True)
    deadline = time.monotonic() + wait_s if wait_s > 0 else None
    while True:
        events = sub.get(0.5)
        if events is not None:
            return events
        if sub.ended.is_set() or (deadline is not None and time.monotonic() > deadline):
            raise InputError(sub.key, "no event packet arrived")


def _camera(calibration: str | None, sensor_size: tuple[int, int], options: dict[str, str]) -> Camera:
    if calibration is None:
        return Camera.default_for(*sensor_size)
    with open_recording(calibration, **options) as rec:
        if rec.camera is None:
            raise InputError(calibration, "holds no calibration")
        if (rec.camera.width, rec.camera.height) != tuple(sensor_size):
            raise InputError(calibration, f"calibration is for {rec.camera.width}x{rec.camera.height}, "
                             f"events come from {sensor_size[0]}x{sensor_size[1]}")
        return rec.camera
