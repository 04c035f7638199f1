"""``event3r-stream publish-events FILE``: replay a recording onto ``event3r/<run>/events``.

Cuts the recording into packets of ``--packet-ms`` of events and sends each when its time
window has passed at ``--speed`` times real time, so a live pipeline sees the stream as a camera
would deliver it. The last packet carries the end-of-stream flag (also after Ctrl-C). A
recording with an IMU also sends it on ``event3r/<run>/imu``: before each event packet, the
samples up to that packet's window end (in the events' time base, with the recording's
``T_cam_imu``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from tqdm import tqdm

from ..errors import InputError
from ..events import Events
from ..io import open_recording
from ..imu import ImuSamples
from ..io.imu_options import add_imu_arguments, apply_imu_options
from ..io.imu_transport import ImuPublisher
from ..io.rosbag import add_topic_arguments, topic_options
from ..io.transport import CLIENT, EventPublisher, add_zenoh_arguments, open_session, session_config

HELP = "replay an event recording onto event3r/<run>/events at real-time speed (drives live mode)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE", help="any recording open_recording reads")
    p.add_argument("--format", help="the recording's format (default: detected)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="times real time (default 1; 0 sends as fast as possible)")
    p.add_argument("--packet-ms", type=float, default=10.0, metavar="MS", help="time span of one packet")
    p.add_argument("--max-packet-events", type=int, default=200_000, metavar="N",
                   help="split packets holding more events than this")
    p.add_argument("--events-key", metavar="KEY", help="publish here instead of event3r/<run>/events")
    p.add_argument("--imu-key", metavar="KEY", help="publish the IMU here instead of event3r/<run>/imu")
    p.add_argument("--wait-subscriber", type=float, default=5.0, metavar="S",
                   help="wait up to S seconds for a subscriber before starting")
    add_topic_arguments(p)
    add_imu_arguments(p)
    add_zenoh_arguments(p, role=CLIENT)


def run(args: argparse.Namespace) -> int:
    if args.speed < 0 or not np.isfinite(args.speed):
        raise InputError("--speed", f"{args.speed} is not a speed (>= 0)")
    if args.packet_ms <= 0 or args.max_packet_events <= 0:
        raise InputError("--packet-ms", "packet size must be positive")
    with open_recording(args.file, args.format, **topic_options(args)) as rec:
        t_first, t_last = rec.time_range()
        width, height = rec.sensor_size
        imu = apply_imu_options(rec, args).imu()
        session = open_session(session_config(args))
        pub = EventPublisher(session, args.run, key=args.events_key)
        imu_feed = None
        if imu is not None and len(imu):
            imu_feed = ImuFeed(ImuPublisher(session, args.run, key=args.imu_key,
                                            T_cam_imu=rec.imu_calibration.T_cam_imu), imu)
        try:
            if not pub.wait_for_subscriber(args.wait_subscriber):
                print(f"no subscriber on {pub.key} after {args.wait_subscriber:g} s; publishing anyway")
            sent, wall = _replay(args, pub, rec.chunks(), t_first, t_last, imu_feed)
        finally:
            if imu_feed is not None:
                imu_feed.send_until(None)
                imu_feed.pub.close()
            pub.publish(Events.empty(width, height), end_of_stream=True)
            pub.close()
            session.close()
    stream_s = (t_last - t_first) / 1e6
    print(f"published {sent[1]} events in {sent[0]} packets on {pub.key}: {stream_s:.2f} s of stream "
          f"in {wall:.2f} s ({stream_s / max(wall, 1e-9):.2f}x real time)")
    if imu_feed is not None:
        print(f"published {imu_feed.sent} IMU samples in {imu_feed.pub.seq} packets on {imu_feed.pub.key}")
    return 0


class ImuFeed:
    """The IMU samples of a replay, sent up to each event packet's window end just before it."""

    def __init__(self, pub: ImuPublisher, samples: ImuSamples):
        self.pub, self.samples = pub, samples
        self.start = int(samples.t[0])
        self.sent = 0

    def send_until(self, t_us: int | None) -> None:
        """Publish the samples not sent yet with ``t < t_us`` (None: all that are left)."""
        end = int(self.samples.t[-1]) + 1 if t_us is None else t_us
        if end <= self.start:
            return
        part = self.samples.window(self.start, end)
        self.pub.publish(part)
        self.sent += len(part)
        self.start = end


def _replay(
    args: argparse.Namespace, pub: EventPublisher, chunks: Iterable[Events], t_first: int, t_last: int,
    imu: ImuFeed | None = None,
) -> tuple[tuple[int, int], float]:
    dt_us = int(round(args.packet_ms * 1000))
    start = time.monotonic()
    packets = events = 0
    with tqdm(total=round((t_last - t_first) / 1e6, 3), desc="publish-events", unit=" s", disable=None) as bar:
        for window_end, packet in packets_of(chunks, t_first, dt_us, args.max_packet_events):
            if args.speed > 0:
                delay = start + (window_end - t_first) / 1e6 / args.speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if imu is not None:
                imu.send_until(window_end)
            pub.publish(packet)
            packets += 1
            events += len(packet)
            bar.update((min(window_end, t_last) - t_first) / 1e6 - bar.n)
            bar.set_postfix(events=events, refresh=False)
    return (packets, events), time.monotonic() - start


def packets_of(
    chunks: Iterable[Events], t_first: int, dt_us: int, max_events: int
) -> Iterator[tuple[int, Events]]:
    """``(window end in us, events)`` for each non-empty ``dt_us`` window from ``t_first`` on,
    windows of more than ``max_events`` events split in several packets."""
    pending: list[Events] = []
    end = t_first + dt_us
    for chunk in chunks:
        while len(chunk):
            i = int(np.searchsorted(chunk.t, end, side="left"))
            if i:
                pending.append(chunk[:i])
            chunk = chunk[i:]
            if len(chunk):  # the window is complete
                yield from _split(end, pending, max_events)
                pending = []
                end += ((int(chunk.t[0]) - end) // dt_us + 1) * dt_us
    yield from _split(end, pending, max_events)


def _split(end: int, parts: list[Events], max_events: int) -> Iterator[tuple[int, Events]]:
    if not parts:
        return
    packet = Events.concatenate(parts)
    for i in range(0, len(packet), max_events):
        yield end, packet[i : i + max_events]
