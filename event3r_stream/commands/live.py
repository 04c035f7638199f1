"""``event3r-stream live``: reconstruct events arriving on a zenoh key (live mode: windows are
dropped, oldest first, when inference falls behind; the drops are counted and published).

IMU packets on ``event3r/<run>/imu`` (or ``--imu-key``) are queued by an
:class:`~event3r_stream.io.imu_transport.ImuSubscriber` declared beside the events one; when one
has arrived by the first event packet (or within ``IMU_GRACE_S`` after it), the reconstruction
gets the samples through :class:`~event3r_stream.runner.ImuInput` (``until(t_us)``), else it runs
without IMU.

``--camera [SERIAL]`` and ``--dv-stream tcp://HOST:PORT`` take the events (and the IMU) from an
iniVation camera or a DV network stream instead of zenoh (:mod:`event3r_stream.io.inivation`);
results still go out on zenoh."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..io import open_recording
from ..imu import ImuCalibration
from ..io.imu_options import add_imu_arguments, read_extrinsic
from ..io.imu_transport import ImuSubscriber
from ..io.inivation import DvSource, dv_calibration, open_camera, open_dv_stream
from ..io.rosbag import add_topic_arguments, topic_options
from ..io.transport import EventSubscriber, open_session, session_config
from ..assembly import load_model, warm_up
from ..runner import ImuInput
from ._pipeline import WARMING_UP, add_pipeline_arguments, ended_state, execute, final_status, pipeline_config

HELP = "reconstruct live events (and IMU) from zenoh (event3r/<run>/events and /imu, or --events-key)"
IMU_GRACE_S = 0.5  # after the first event packet, how long to wait for a first IMU packet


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
    p.add_argument("--imu-key", metavar="KEY", help="zenoh key of the IMU packets (default event3r/<run>/imu)")
    add_topic_arguments(p)  # of the --calibration recording
    add_imu_arguments(p)  # over the packets' T_cam_imu; the offset is added to their stamps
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
            imu_sub, sub = _sources(session, args)
            first = _first_packet(sub, args.wait)
            camera = _camera(args.calibration, first.sensor_size, topic_options(args), sub)
            imu = _imu_input(imu_sub, args) if imu_sub is not None else _dv_imu(sub, args)
        except BaseException as exc:
            final_status(session, args, ended_state(exc))
            raise

        def chunks():
            yield first
            yield from sub

        execute(args, cfg, camera, chunks(), live=True, session=session, predictor=predictor, imu=imu)
        stats = sub.stats()
        print(f"event packets: {stats['received']} received, {stats['malformed']} malformed (skipped), "
              f"{stats['lost']} lost")
        sub.close()
        if imu_sub is not None:
            if imu is not None:
                s = imu_sub.stats()
                print(f"IMU packets: {s['received']} received ({s['samples']} samples), {s['malformed']} malformed "
                      f"(skipped), {s['lost']} lost, {s['late']} samples too late")
            imu_sub.close()
    finally:
        session.close()
    return 0


def _sources(session: Any, args: argparse.Namespace) -> tuple[ImuSubscriber | None, EventSubscriber | DvSource]:
    """The IMU subscriber (None for a dv-processing source: it brings its own IMU) and the events' source."""
    if args.camera is not None:
        return None, open_camera(args.camera or None)
    if args.dv_stream:
        return None, open_dv_stream(args.dv_stream)
    imu_sub = ImuSubscriber(session, args.run, key=args.imu_key, offset_us=args.imu_time_offset_us or 0)
    return imu_sub, EventSubscriber(session, args.run, key=args.events_key)


def _dv_imu(source: DvSource, args: argparse.Namespace) -> ImuInput | None:
    """The IMU of a camera or DV stream that carries one (its stamps share the events' clock)."""
    if not source.has_imu:
        return None
    T = read_extrinsic(args.imu_extrinsic).T_cam_imu if args.imu_extrinsic is not None else np.eye(4)
    print(f"IMU of {source.key}: using it", flush=True)
    return ImuInput(ImuCalibration(T), source.until)


def _first_packet(sub: EventSubscriber | DvSource, wait_s: float):
    print(f"waiting for events on {sub.key}", flush=True)
    deadline = time.monotonic() + wait_s if wait_s > 0 else None
    while True:
        events = sub.get(0.5)
        if events is not None:
            return events
        if sub.ended.is_set() or (deadline is not None and time.monotonic() > deadline):
            raise InputError(sub.key, "no event packet arrived")


def _imu_input(sub: ImuSubscriber, args: argparse.Namespace) -> ImuInput | None:
    """The IMU feed when IMU packets come (the extrinsic: ``--imu-extrinsic``, else the packets')."""
    if not sub.first.wait(IMU_GRACE_S):
        return None
    T = read_extrinsic(args.imu_extrinsic).T_cam_imu if args.imu_extrinsic is not None else sub.T_cam_imu
    print(f"IMU packets on {sub.key}: using them", flush=True)
    return ImuInput(ImuCalibration(T), sub.until)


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
