"""``event3r-stream live``: reconstruct events arriving on a zenoh key (live mode: windows are
dropped, oldest first, when inference falls behind; the drops are counted and published).

``--camera [SERIAL]`` and ``--dv-stream tcp://HOST:PORT`` take the events from an iniVation
camera or a DV network stream instead of zenoh (:mod:`event3r_stream.io.inivation`); results
still go out on zenoh."""

from __future__ import annotations

import argparse
import time
from typing import Any

from ..camera import Camera
from ..errors import InputError
from ..io import open_recording
from ..io.inivation import DvSource, dv_calibration, open_camera, open_dv_stream
from ..io.rosbag import add_topic_arguments, topic_options
from ..io.transport import EventSubscriber, open_session, session_config
from ..assembly import load_model, warm_up
from ._pipeline import WARMING_UP, add_pipeline_arguments, ended_state, execute, final_status, pipeline_config

HELP = "reconstruct live events from zenoh (event3r/<run>/events, or --events-key)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--events-key", metavar="KEY", help="zenoh key of the event packets (default event3r/<run>/events)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--camera", nargs="?", const="", metavar="SERIAL",
                        help="events and IMU from a connected iniVation camera (dv-processing; the first one "
                        "found, or the one with SERIAL) instead of zenoh")
    source.add_argument("--dv-stream", metavar="tcp://HOST:PORT",
                        help="events and IMU from a DV network stream (DV's network output) instead of zenoh")
    p.add_argument("--calibration", metavar="FILE",
                   help="a recording whose calibration to use, or with --camera / --dv-stream a DV calibration "
                   "file (.xml, .json) (default: a 60-degree pinhole guess)")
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
            sub = _source(session, args)
            first = _first_packet(sub, args.wait)
            camera = _camera(args.calibration, first.sensor_size, topic_options(args), sub)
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


def _source(session: Any, args: argparse.Namespace) -> EventSubscriber | DvSource:
    """The events' source: a camera, a DV stream, or the zenoh key."""
    if args.camera is not None:
        return open_camera(args.camera or None)
    if args.dv_stream:
        return open_dv_stream(args.dv_stream)
    return EventSubscriber(session, args.run, key=args.events_key)


def _first_packet(sub: EventSubscriber | DvSource, wait_s: float):
    print(f"waiting for events on {sub.key}", flush=True)
    deadline = time.monotonic() + wait_s if wait_s > 0 else None
    while True:
        events = sub.get(0.5)
        if events is not None:
            return events
        if sub.ended.is_set() or (deadline is not None and time.monotonic() > deadline):
            raise InputError(sub.key, "no event packet arrived")


def _camera(calibration: str | None, sensor_size: tuple[int, int], options: dict[str, str],
            source: EventSubscriber | DvSource) -> Camera:
    if calibration is None:
        return Camera.default_for(*sensor_size)
    if isinstance(source, DvSource) and calibration.lower().endswith((".xml", ".json")):
        return dv_calibration(calibration, source.camera_name, sensor_size)
    with open_recording(calibration, **options) as rec:
        if rec.camera is None:
            raise InputError(calibration, "holds no calibration")
        if (rec.camera.width, rec.camera.height) != tuple(sensor_size):
            raise InputError(calibration, f"calibration is for {rec.camera.width}x{rec.camera.height}, "
                             f"events come from {sensor_size[0]}x{sensor_size[1]}")
        return rec.camera
